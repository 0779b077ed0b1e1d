"""The PyBullet cloth world, the paper's tasks, Gymnasium environments and a simulated camera.

Importing this package registers ``hgcr/DiagonalFold-v0``, ``hgcr/AxisFold-v0`` and
``hgcr/Flatten-v0``; mode and options are keyword arguments of `gymnasium.make`.
"""

import gymnasium as gym

ENV_IDS = {
    "diagonal-fold": "hgcr/DiagonalFold-v0",
    "axis-fold": "hgcr/AxisFold-v0",
    "flatten": "hgcr/Flatten-v0",
}

for _task, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(_id, entry_point="common.sim.env:ClothEnv", kwargs={"task": _task},
                     disable_env_checker=True)
