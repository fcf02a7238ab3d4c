"""Learning environments on the one-process engine (issue 37): Gymnasium and PettingZoo.

``import platoon.envs`` registers ``platoon/Follower-v0`` with Gymnasium
(``gymnasium.make("platoon/Follower-v0", config="paper", overrides=[...])``; without the import,
``gymnasium.make("platoon.envs:platoon/Follower-v0")``).  Needs the ``learn`` extra
(``pip install 'platoon[learn]'``): the core imports neither Gymnasium nor PettingZoo.
"""

from __future__ import annotations

import gymnasium

from platoon.envs.follower import FollowerEnv
from platoon.envs.parallel import PlatoonParallelEnv

__all__ = ["FollowerEnv", "PlatoonParallelEnv", "register_envs"]


def register_envs() -> None:
    """Register ``platoon/Follower-v0`` (once; what the ``gymnasium.envs`` entry point calls)."""
    if "platoon/Follower-v0" not in gymnasium.registry:
        gymnasium.register("platoon/Follower-v0", entry_point="platoon.envs.follower:FollowerEnv")


register_envs()
