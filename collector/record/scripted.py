"""The simulated, scripted recording path: the simulator is stepped at the control rate, the expert's move is mapped
onto the task spec's action with the same sign pattern, and every sensor sample is written with its capture time."""
from __future__ import annotations

import numpy as np

from ..format.dataset import Dataset
from ..format.spec import TaskSpec
from .devices.sim import SimRobot
from .recorder import MAX_EPISODE_S, RecorderConfig, Session


def record_scripted(ds: Dataset, spec: TaskSpec, params: dict, seed: int, operator: str = "scripted",
                    sim_params: dict | None = None, max_seconds: float = MAX_EPISODE_S,
                    encodings: dict | None = None, display=None):
    """Record one episode of the simulator driven by its scripted expert; register it and return its catalog row.

    The simulator runs at full speed through the same threaded recorder as live teleoperation (offline mode: the
    recorder blocks the simulator rather than drop a frame)."""
    robot = SimRobot(spec, params, sim_params, realtime=False)
    with Session(ds, spec, params, robot, operator, "scripted", max_seconds=max_seconds,
                 config=RecorderConfig(encodings=dict(encodings or {})), display=display,
                 meta={"sim_params": sim_params or {}}, check_space=False) as session:
        take = session.begin(seed)
        try:
            expert = robot.expert(seed)
            while not take.done:
                signs = expert.act(robot.obs, robot.info)
                if signs is None:
                    break
                take.step(spec.action_for_signs(np.sign(signs).astype(int)))
            result = {k: v for k, v in take.last_info.items()
                      if k != "truth" and isinstance(v, (int, float, bool, str))}
            return take.save(result=result)
        except BaseException:
            # Ctrl-C or a failure: finish the file properly and keep it, marked, rather than lose what was recorded.
            take.interrupted()
            raise
