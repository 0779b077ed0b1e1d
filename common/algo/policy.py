"""The policy alone: what an actor, the robot gateway or a demo page needs to act, and nothing to learn.

    p_g = H(s),   (δ, p_p) = scale(tanh μ((s − mean) / std, onehot(p_g)))   [+ N(0, σ²) when exploring]

A `Policy` holds μ, the grasp selector of its variant (HTSK, D_grasp labels, uniform, or a neural head),
the state normaliser and the action scale. It is built from a weights message (anything with the
fields of `common.bus.messages.Weights`) or from a checkpoint of `hgcr train` or of the learner, and
acts exactly as :meth:`HGCRDDPG.act` of the agent the weights came from.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from common.algo.htsk import GraspSelector
from common.algo.networks import EnsembleMLP, mlp
from common.algo.variants import Variant, variant
from common.tasks import ActionScale, TaskSpec, task_spec


def read_checkpoint(path: str | Path) -> Any:
    """The object a checkpoint file holds; FileNotFoundError or a ValueError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, weights_only=False, map_location="cpu")
    except Exception as e:  # a truncated or foreign file: pickle, zip and torch errors alike
        raise ValueError(f"{path} is not a readable checkpoint ({type(e).__name__}: {e})") from None


class WeightsLike(Protocol):
    """The fields of a weights message that a policy is built from (`common.bus.messages.Weights`:
    depth, width and σ are None only in a v1 message that `check` has not filled)."""

    version: int
    algo: str
    task: str
    actor: dict[str, np.ndarray]
    selector: dict[str, np.ndarray]
    depth: int | None
    width: int | None
    negative_slope: float | None
    explore_sigma: float | None
    grasp_epsilon: float | None

    def action_scale(self) -> ActionScale: ...


def _shape(msg: WeightsLike) -> tuple[int, int, float]:
    """(depth, width, σ) of a checked message; ValueError naming what an unchecked one lacks."""
    if msg.depth is None or msg.width is None or msg.explore_sigma is None:
        missing = [n for n in ("depth", "width", "explore_sigma") if getattr(msg, n) is None]
        raise ValueError(f"weights version {msg.version} without {', '.join(missing)}: check() the message first")
    return msg.depth, msg.width, msg.explore_sigma


def _check(module: nn.Module, prefix: str, arrays: dict[str, Any]) -> None:
    """ValueError naming the first ``prefix + name`` tensor of ``module`` that is missing or misshapen."""
    for k, v in module.state_dict().items():
        a = arrays.get(prefix + k)
        if a is None or tuple(np.shape(a)) != tuple(v.shape):
            raise ValueError(f"weights: `{prefix}{k}` is missing or has shape "
                             f"{None if a is None else tuple(np.shape(a))}, expected {tuple(v.shape)}")


def _tensor(a: Any) -> torch.Tensor:
    """A tensor of its own (checkpoints hold tensors; decoded messages hold read-only numpy views)."""
    return a.detach().clone() if isinstance(a, torch.Tensor) else torch.from_numpy(np.array(a))


def _load(module: nn.Module, prefix: str, arrays: dict[str, Any]) -> None:
    module.load_state_dict({k: _tensor(arrays[prefix + k]) for k in module.state_dict()})


class Policy:
    """μ, H, the normaliser and the action scale of one algorithm on one task."""

    def __init__(self, algo: int | str | Variant, task: str | TaskSpec, depth: int, width: int,
                 scale: ActionScale, explore_sigma: float = 0.1, seed: int = 0, negative_slope: float = 0.0,
                 grasp_epsilon: float = 0.0) -> None:
        self.variant = algo if isinstance(algo, Variant) else variant(algo)
        self.spec = task if isinstance(task, TaskSpec) else task_spec(task)
        self.depth, self.width, self.scale, self.explore_sigma = int(depth), int(width), scale, float(explore_sigma)
        self.rng = np.random.default_rng(seed)
        self.grasp_epsilon = float(grasp_epsilon)
        """While exploring, the chance of a uniformly drawn endpoint instead of H's (the weights' or
        the checkpoint's `HGCRConfig.grasp_epsilon`)."""
        k, d = self.spec.endpoints, self.spec.state_dim
        self.negative_slope = float(negative_slope)
        self.actor = EnsembleMLP(1, d + (k if self.variant.cpl else 0), 6, self.width, self.depth, self.negative_slope)
        self.actor.requires_grad_(False)
        self.selector = GraspSelector(d, k)
        self.labels: list[int] = []
        self.grasp_net = (mlp(d, k, self.width, self.depth, self.negative_slope) if self.variant.grasp == "neural"
                          else None)
        self.mean = np.zeros(d, np.float32)
        self.std = np.ones(d, np.float32)
        self.version = -1
        """The weights version this policy acts with (-1: none loaded)."""

    @property
    def task(self) -> str:
        return self.spec.name

    # --- loading ----------------------------------------------------------------------------------

    @classmethod
    def from_weights(cls, msg: WeightsLike, seed: int = 0) -> Policy:
        depth, width, sigma = _shape(msg)
        policy = cls(msg.algo, msg.task, depth, width, msg.action_scale(), sigma, seed, msg.negative_slope or 0.0)
        policy.load_weights(msg)
        return policy

    def fits(self, msg: WeightsLike) -> bool:
        """Whether ``msg`` has this policy's algorithm, task, network shape and action scale."""
        return (variant(msg.algo) == self.variant and msg.task == self.task and msg.depth == self.depth
                and msg.width == self.width and (msg.negative_slope or 0.0) == self.negative_slope
                and msg.action_scale() == self.scale)

    def load_weights(self, msg: WeightsLike) -> None:
        """Take the tensors of ``msg`` (same algorithm and shape; see :meth:`fits`). Nothing changes
        when a tensor is missing or misshapen: the ValueError names it."""
        if not self.fits(msg):
            raise ValueError(f"weights version {msg.version} are for algorithm {msg.algo}, task {msg.task}, "
                             f"{msg.depth}×{msg.width} networks of negative slope {msg.negative_slope or 0.0}, "
                             f"{msg.action_scale()}; this policy is {self.variant.code}, {self.task}, "
                             f"{self.depth}×{self.width} of slope {self.negative_slope}, {self.scale}")
        self._load_arrays(msg.actor, msg.selector)
        self.explore_sigma = float(_shape(msg)[2])
        self.grasp_epsilon = float(msg.grasp_epsilon or 0.0)
        self.version = int(msg.version)

    def _load_arrays(self, actor: dict[str, Any], selector: dict[str, Any]) -> None:
        d = self.spec.state_dim
        for name in ("state_mean", "state_std"):
            if name not in actor or np.shape(actor[name]) != (d,):
                raise ValueError(f"weights: `{name}` is missing or is not ({d},)")
        rule = self.variant.grasp
        if rule == "htsk":
            for name in ("mean", "std"):
                if name not in selector or np.shape(selector[name]) != (d,):
                    raise ValueError(f"weights: selector `{name}` is missing or is not ({d},)")
        # check everything before changing anything: a rejected message leaves the last good policy
        for module, prefix, arrays in self._modules(actor, selector):
            _check(module, prefix, arrays)
        for module, prefix, arrays in self._modules(actor, selector):
            _load(module, prefix, arrays)
        self.mean = np.array(actor["state_mean"], np.float32)
        self.std = np.array(actor["state_std"], np.float32)
        if rule == "htsk":
            self.selector.mean = np.array(selector["mean"], np.float32)
            self.selector.std = np.array(selector["std"], np.float32)
        elif rule == "random":
            self.labels = [int(v) for v in np.asarray(selector.get("labels", []))]

    def _modules(self, actor: dict[str, Any], selector: dict[str, Any]) -> list[tuple[nn.Module, str, dict]]:
        out: list[tuple[nn.Module, str, dict]] = [(self.actor, "mu.", actor)]
        if self.variant.grasp == "htsk":
            out.append((self.selector.model, "htsk.", selector))
        elif self.grasp_net is not None:
            out.append((self.grasp_net, "net.", selector))
        return out

    @classmethod
    def from_checkpoint(cls, path: str | Path, task: str | None = None, seed: int = 0) -> Policy:
        """The policy of a checkpoint written by `hgcr train` (``checkpoint.pt``) or by the learner
        (``learner.pt``). ``task`` is needed only for checkpoints that do not name theirs."""
        return cls.from_checkpoint_data(read_checkpoint(path), path, task, seed)

    @classmethod
    def from_checkpoint_data(cls, d: Any, path: str | Path, task: str | None = None, seed: int = 0) -> Policy:
        """`from_checkpoint` of a file already read (`read_checkpoint`); ``path`` names it in errors."""
        if not isinstance(d, dict) or "agent" not in d:
            raise ValueError(f"{path} is not a checkpoint of hgcr train or of the learner (no `agent` entry)")
        agent = d["agent"]
        task = d.get("task") or task
        if task is None:
            raise ValueError(f"{path} does not name its task: pass it (e.g. task='diagonal-fold')")
        spec = task_spec(task)
        if (agent["state_dim"], agent["k"]) != (spec.state_dim, spec.endpoints):
            raise ValueError(f"{path} holds a policy for {agent['state_dim']}-d states and {agent['k']} endpoints, "
                             f"not for {task}")
        cfg = agent["config"]
        scale = (ActionScale(agent["scale"]["delta_max"], np.asarray(agent["scale"]["p_p_low"]),
                             np.asarray(agent["scale"]["p_p_high"]), agent["scale"].get("frame", "base"),
                             spec.endpoints) if "scale" in agent else spec.action_scale())
        policy = cls(agent["variant"], spec, cfg["depth"], cfg["width"], scale, cfg["explore_sigma"], seed,
                     cfg.get("negative_slope", 0.0),  # (checkpoints before these settings: ReLU, no ε)
                     cfg.get("grasp_epsilon", 0.0))
        actor = {f"mu.{k}": v for k, v in agent.get("actor_avg", agent["actor"]).items()}  # μ̄ where kept
        actor["state_mean"], actor["state_std"] = agent["mean"], agent["std"]
        sel = agent["selector"]
        selector: dict[str, Any] = {}
        if policy.variant.grasp == "htsk":
            selector = {f"htsk.{k}": v for k, v in sel["model"].items()} | {"mean": sel["mean"], "std": sel["std"]}
        elif policy.variant.grasp == "random":
            selector = {"labels": sel["labels"]}
        elif policy.variant.grasp == "neural":
            selector = {f"net.{k}": v for k, v in agent["grasp_net"].items()}
        policy._load_arrays(actor, selector)
        policy.version = int(agent["version"])
        return policy

    # --- acting -----------------------------------------------------------------------------------

    def select_grasp(self, states: np.ndarray) -> np.ndarray:
        """p_g for each state row, by the variant's rule."""
        states = np.atleast_2d(states)
        rule, k = self.variant.grasp, self.spec.endpoints
        if rule == "htsk":
            return self.selector(states)
        if rule == "uniform" or (rule == "random" and not self.labels):
            return self.rng.integers(k, size=len(states))
        if rule == "random":
            return np.asarray(self.labels)[self.rng.integers(len(self.labels), size=len(states))]
        assert self.grasp_net is not None
        with torch.no_grad():
            return self.grasp_net(self._norm(states)).argmax(dim=1).numpy()

    def _norm(self, s: np.ndarray) -> torch.Tensor:
        return torch.as_tensor((np.asarray(s, np.float32) - self.mean) / self.std)

    def act(self, state: np.ndarray, explore: bool = False) -> dict[str, Any]:
        """An action {p_g, delta, p_p} (metres, robot base frame) for one state s_t."""
        state = np.asarray(state, np.float32)
        if state.shape != (self.spec.state_dim,) or not np.isfinite(state).all():
            raise ValueError(f"state must be {self.spec.state_dim} finite numbers for {self.task}, "
                             f"got shape {state.shape}")
        p_g = int(self.select_grasp(state[None])[0])
        if explore and self.grasp_epsilon and self.rng.random() < self.grasp_epsilon:
            p_g = int(self.rng.integers(self.spec.endpoints))
        delta, p_p = self.place(state, p_g, explore)
        return {"p_g": p_g, "delta": delta, "p_p": p_p}

    def place(self, state: np.ndarray, p_g: int, explore: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """μ's (δ, p_p) for a checked state s_t (float32) and the endpoint p_g grasped: `act`'s second
        half, also for a p_g chosen elsewhere (another policy's H, to tell H's part from μ's)."""
        x = self._norm(state[None])
        if self.variant.cpl:
            x = torch.cat([x, F.one_hot(torch.tensor([p_g]), self.spec.endpoints).float()], dim=-1)
        with torch.no_grad():
            b = torch.tanh(self.actor(x[None])[0])[0].numpy()
        if explore:
            b = np.clip(b + self.rng.normal(0.0, self.explore_sigma, 6), -1, 1)
        return self.scale.from_unit(b, state, p_g)
