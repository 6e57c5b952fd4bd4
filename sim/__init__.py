"""2-D pymunk stand-in for the paper's two tasks, with camera, depth, touch, sound and proprioception.

    env = sim.make("pouring", initial_mass_g=120)
    obs = env.reset(seed=0)
    expert = env.expert(seed=0)
    while (signs := expert.act(obs, info)) is not None:
        obs, reward, terminated, truncated, info = env.step(env.move_for(signs))
"""
from .core import SensorConfig, StreamInfo, Env
from .pouring import PouringEnv, PouringConfig
from .peg import PegEnv, PegConfig

_ENVS = {"pouring": (PouringEnv, PouringConfig), "peg_insertion": (PegEnv, PegConfig)}
TASKS = tuple(_ENVS)


def make(task: str, **params) -> Env:
    """Build a task's env; params are fields of its config dataclass (plus sensors=SensorConfig or dict)."""
    if task not in _ENVS:
        raise ValueError(f"unknown sim task {task!r}; choose one of {TASKS}")
    env_cls, cfg_cls = _ENVS[task]
    sensors = params.pop("sensors", None)
    if isinstance(sensors, dict):
        sensors = SensorConfig(**sensors)
    try:
        cfg = cfg_cls(**params)
    except TypeError as e:
        raise TypeError(f"bad parameter for sim task {task!r}: {e}") from None
    return env_cls(cfg, sensors or SensorConfig())


def default_steps(task: str) -> dict:
    """Sign-pattern name -> relative move (m, rad) at the official code's step sizes (before step_scale)."""
    if task not in _ENVS:
        raise ValueError(f"unknown sim task {task!r}; choose one of {TASKS}")
    return _ENVS[task][0].default_steps()


__all__ = ["make", "default_steps", "TASKS", "SensorConfig", "StreamInfo", "Env", "PouringEnv", "PegEnv",
           "PouringConfig", "PegConfig"]
