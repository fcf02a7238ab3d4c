"""Who is in the platoon and who follows whom: one definition for every node and tool."""

from __future__ import annotations

__all__ = ["robot_names", "predecessor", "follower_index"]


def robot_names(followers: int) -> list[str]:
    """``["leader", "f1", ..., "fK"]``."""
    return ["leader"] + [f"f{k}" for k in range(1, followers + 1)]


def follower_index(robot: str) -> int:
    """``k`` of follower ``fk`` (k >= 1); ValueError for a name that is not a follower's."""
    if not (robot.startswith("f") and robot[1:].isdigit() and int(robot[1:]) >= 1):
        raise ValueError(f"not a follower name (f1, f2, ...): {robot!r}")
    return int(robot[1:])


def predecessor(robot: str) -> str:
    """The robot that ``robot`` follows: ``f1`` follows ``leader``, ``fk`` follows ``f(k-1)``."""
    k = follower_index(robot)
    return "leader" if k == 1 else f"f{k - 1}"
