"""What the plausibility gates (common/perception/gates.py) are set against: the perceived endpoints' highest
point and f_t on the simulated camera's frames, beside the mesh's highest node, for each task."""
import json

import numpy as np

from common.sim.env import ClothEnv
from common.sim.oracle import oracle_action
from services.output import provenance

out = {"command": "python experiments/gate_limits.py > docs/results/perception-gates/heights.json (seeds 1000-1003, up to 4 oracle actions each, state_source camera)", **provenance(), "tasks": {}}
# (the camera env now refuses a state that fails a gate: such a step ends the episode, counted below)
for task in ("diagonal-fold", "axis-fold", "flatten"):
    env = ClothEnv(task, state_source="camera")
    k = env.spec_task.endpoints
    zs, fs, mesh, refused = [], [], [], []
    for seed in range(1000, 1004):
        s, info = env.reset(seed=seed); t = 0; done = trunc = False
        while True:
            ends = s[:3 * k].reshape(k, 3); zs.append(float(ends[:, 2].max())); fs.append(float(s[-1]))
            mesh.append(float(env.world.nodes()[:, 2].max()))
            if done or trunc or t >= 4: break
            try: a = oracle_action(env, t)
            except Exception: a = {"p_g": 0, "delta": np.zeros(3), "p_p": ends[0] + [0.05, 0.0, 0.0]}
            s, r, done, trunc, info = env.step(a); t += 1
            if str(info.get("error", "")).startswith("perception"): refused.append(info["error"])
    env.close()
    out["tasks"][task] = {"frames": len(zs), "endpoint_z_max_m": round(max(zs), 4), "mesh_z_max_m": round(max(mesh), 4),
                          "f_t_min": round(min(fs), 4), "f_t_max": round(max(fs), 4), "refused": refused}
print(json.dumps(out, indent=1))
