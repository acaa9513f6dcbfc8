"""MuJoCo environments: scene, embodiments (Franka, human hand), tasks, observations, wrappers.

``import dgacrl.envs`` registers the Gymnasium IDs (``dgacrl/FrankaBox-v0``, ``dgacrl/HandBox-v0``, and the
atomic interactions ``dgacrl/{Franka,Hand}{Push,Lift,Move,PushBox}-v0``).
"""

from dgacrl.envs.manip_env import ManipulationEnv
from dgacrl.envs.observation import TOKEN_DIM, ObservationConfig
from dgacrl.envs.registry import EMBODIMENTS, SIM_VERSION, TASKS, env_id, make_env, register_envs
from dgacrl.envs.torchrl_env import make_torchrl_env

register_envs()

__all__ = ["ManipulationEnv", "ObservationConfig", "SIM_VERSION", "TOKEN_DIM", "TASKS", "EMBODIMENTS", "env_id",
           "make_env", "make_torchrl_env", "register_envs"]
