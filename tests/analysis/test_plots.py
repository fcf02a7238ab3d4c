"""Figures a reader can tell apart: one look per robot, the same in every figure of a report."""

import math

import pytest

from platoon.analysis.plots import robot_styles
from platoon.problem.chain import robot_names


@pytest.mark.parametrize("followers", [1, 8, 10, 11, 20, 21, 64])
def test_no_two_robots_look_alike(followers):
    names = robot_names(followers)
    styles = robot_styles(names)
    looks = {
        (tuple(s["color"]) if not isinstance(s["color"], str) else s["color"], s["ls"])
        for s in styles.values()
    }
    assert len(looks) == len(names)
    assert styles["leader"]["color"] == "black"
    # Within one palette round every follower has its own colour (line styles only past it).
    round_ = 10 if followers <= 10 else 20
    colours = [tuple(styles[n]["color"]) for n in names[1 : 1 + min(followers, round_)]]
    assert len(set(colours)) == len(colours)


def test_a_robot_has_the_same_look_in_every_figure_of_a_report(tmp_path, monkeypatch):
    """The plane, the gaps and the step times of a real report: each robot one colour throughout."""
    from pathlib import Path

    from matplotlib.colors import to_rgba

    from platoon.analysis import plots
    from platoon.io.recording import read_recording

    figures = {}

    def keep(sheet, fig, name):  # the figure as drawn, before it is written and closed
        figures[name] = fig
        sheet.paths.append(sheet.out / name)

    monkeypatch.setattr(plots._Sheet, "save", keep)
    rec = read_recording(Path(__file__).resolve().parents[2] / "recordings" / "golden" / "lockstep_k2.mcap")
    plots.write_figures(rec, tmp_path, decel_start=None)
    looks: dict[str, set] = {}
    for line in figures["plane.png"].axes[0].get_lines():
        if not line.get_label().startswith("_"):
            looks.setdefault(line.get_label(), set()).add(to_rgba(line.get_color()))
    for line in figures["gap.png"].axes[0].get_lines():
        robot = line.get_label().split(" to ")[0]
        if robot in looks:
            looks[robot].add(to_rgba(line.get_color()))
    boxes = figures["solve_time.png"].axes[0]
    names = [t.get_text() for t in boxes.get_xticklabels()]
    for name, patch in zip(names, boxes.patches):
        looks[name].add(to_rgba(patch.get_facecolor(), alpha=1.0)[:3] + (1.0,))
    assert set(looks) == {"leader", "f1", "f2"} and names == ["f1", "f2"]
    assert all(len(colours) == 1 for colours in looks.values()), looks
    assert looks["leader"] == {to_rgba("black")}
    assert len({next(iter(c)) for c in looks.values()}) == 3  # and no two alike


def test_a_robot_with_slower_wheels_plans_within_them_and_its_figure_says_so(tmp_path, monkeypatch):
    """Issue 36, item 6: robots.f2.robot.omega_max = 4: its MPC planned at ±2 pi, the world clipped."""
    from agents.local import LocalEngine
    from platoon.analysis import plots
    from platoon.analysis.metrics import summary
    from platoon.config import load_config

    over = ["platoon.followers=3", "robots.f2.robot.omega_max=4", "sim.duration=12", "sim.seed=2"]
    res = LocalEngine(load_config(None, over), record=False).run()
    m = summary(res.kept)["followers"]
    assert m["f2"]["saturated_commands"] == 0 and m["f2"]["max_abs_omega"] <= 4.0 + 1e-9
    assert m["f1"]["max_abs_omega"] > 4.0  # the others drive on their own wheels, faster
    figures = {}

    def keep(sheet, fig, name):
        figures[name] = fig
        sheet.paths.append(sheet.out / name)

    monkeypatch.setattr(plots._Sheet, "save", keep)
    plots.write_figures(res.kept, tmp_path, decel_start=None)

    def limit_lines(name):
        ax = figures[name].axes[0]
        return sorted(line.get_ydata()[0] for line in ax.get_lines() if line.get_linestyle() == "--")

    assert limit_lines("f2_input.png") == [-4.0, 4.0]
    assert limit_lines("f1_input.png") == pytest.approx([-2 * math.pi, 2 * math.pi])
