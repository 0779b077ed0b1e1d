"""Each cloth task's definition, shared by the simulator, the learner, the NMPC workers and the gateway.

- `spec`: the three tasks (state layout, endpoints, t_m, t_n) and their rules on state vectors;
- `rewards`: the paper's e_t, rewards and the "advanced" rule of D_grasp;
- `workspace`: the table's placement box, the grasp offset bound and the action scale.

Nothing here imports the simulator, Zenoh or torch.
"""

from common.tasks.rewards import CLOTH_SIDE_M, T_Z, advances_task, reward, task_error
from common.tasks.spec import MODES, TASKS, Mode, TaskName, TaskSpec, task_spec
from common.tasks.workspace import (
                                    DELTA_MAX,
                                    PLACE_Z_MAX,
                                    PLACEMENT_FRAMES,
                                    TABLE_CENTRE,
                                    TABLE_HALF,
                                    ActionScale,
                                    workspace_box,
)

__all__ = ["CLOTH_SIDE_M", "T_Z", "advances_task", "reward", "task_error", "MODES", "TASKS", "Mode", "TaskName", "TaskSpec",
           "task_spec", "DELTA_MAX", "PLACE_Z_MAX", "PLACEMENT_FRAMES", "TABLE_CENTRE", "TABLE_HALF", "ActionScale",
           "workspace_box"]
