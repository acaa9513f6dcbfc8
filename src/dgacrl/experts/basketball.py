"""Scripted expert for Basketball: above the ball → descend → close → lift straight up off the sofa →
carry it above the hoop → lower it until it hangs just above the ring → open (it drops through the ring
into the box) → retreat upwards.

Reads only the observation: token 0 = ball, token 2 = hoop (its centre), and the wrist state. Heights are
world z above the table top.
"""

from __future__ import annotations

import numpy as np

from dgacrl import keys
from dgacrl.envs.tasks.basketball import BasketballConfig
from dgacrl.experts.waypoints import Phase, WaypointExpert, token_pose

BALL, HOOP = 0, 2


class BasketballExpert(WaypointExpert):
    """Teleoperation surrogate for Basketball, for any embodiment.

    ``hover``: approach height above the ball's centre; ``carry``: the ball centre's height above the
    hoop while it is carried over; ``drop``: the ball bottom's gap above the ring's top at release.
    """

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: BasketballConfig = BasketballConfig(),
                 hover: float = 0.08, carry: float = 0.11, drop: float = 0.025, yaw: float = 0.0):
        self.cfg = cfg
        self.memo: dict = {}
        r = cfg.ball_radius
        hoop_z = cfg.hoop_center[2]
        carry_z = min(hoop_z + carry, 0.38)
        release_z = hoop_z + cfg.hoop_tube + drop + r

        def ball(obs):
            return token_pose(obs, BALL)[0]

        def hoop(obs):
            return token_pose(obs, HOOP)[0]

        def wrist(obs):
            return np.asarray(obs[keys.WRIST][:3], dtype=np.float64)

        def lift(obs):  # straight up from where the ball was grasped
            if "lift" not in self.memo:
                self.memo["lift"] = wrist(obs)
            return np.array([*self.memo["lift"][:2], carry_z])

        def retreat(obs):
            if "retreat" not in self.memo:
                self.memo["retreat"] = wrist(obs)
            return np.array([*self.memo["retreat"][:2], carry_z])

        phases = [
            Phase("approach", lambda o: (ball(o) + [0, 0, hover], yaw, 0.0), tol=0.015, timeout=40,
                  max_step=0.035, group="grasp"),
            Phase("descend", lambda o: (ball(o), yaw, 0.0), tol=0.008, timeout=20, max_step=0.02, group="grasp"),
            Phase("close", lambda o: (ball(o), None, 1.0), tol=1.0, hold=5, timeout=8, group="grasp"),
            Phase("lift", lambda o: (lift(o), None, 1.0), tol=0.02, timeout=25, max_step=0.025, noisy=False),
            Phase("transport", lambda o: (np.array([*hoop(o)[:2], carry_z]), None, 1.0), tol=0.015, timeout=40,
                  max_step=0.025, group="drop"),
            Phase("lower", lambda o: (np.array([*hoop(o)[:2], release_z]), None, 1.0), tol=0.01, timeout=20,
                  max_step=0.015, group="drop"),
            Phase("release", lambda o: (np.array([*hoop(o)[:2], release_z]), None, 0.0), tol=1.0, hold=4,
                  timeout=6, group="drop"),
            Phase("retreat", lambda o: (retreat(o), None, 0.0), tol=0.02, timeout=1000, max_step=0.02,
                  noisy=False),
        ]
        super().__init__(phases, noise=noise, seed=seed)

    def reset(self, seed: int | None = None) -> None:
        self.memo.clear()
        super().reset(seed)
