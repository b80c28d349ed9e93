"""What `nvsgrasp run` shows while a run goes (flows/progress.py): plain lines off a terminal, a live display on one."""

import io

from flows import progress
from flows.progress import RunState, TerminalProgress


def _drive(obs) -> None:
    """Two scenes as the flow's scheduler reports them: 0000 finishes, 0001 fails in detect."""
    obs.run_started("abc123", ["0000", "0001"])
    for scene in ("0000", "0001"):
        for stage in ("load", "views", "splat", "render", "detect"):
            obs.stage_started(scene, stage)
            if not (scene == "0001" and stage == "detect"):
                obs.stage_finished(scene, stage)
    for b in ("raw", "nms", "cluster"):
        obs.stage_started("0000", f"post-{b}")
    for b in ("raw", "nms", "cluster"):
        obs.stage_finished("0000", f"post-{b}")
        obs.stage_started("0000", f"eval-{b}")
        obs.stage_finished("0000", f"eval-{b}")
    obs.scene_finished("0000", None)
    obs.stage_finished("0001", "detect")
    obs.scene_finished("0001", "detect: ValueError: a bad cloud\nsecond line")
    obs.run_finished()


def test_plain_lines_when_not_a_terminal():
    out = io.StringIO()
    _drive(TerminalProgress(out))  # a StringIO is not a terminal: plain lines
    lines = out.getvalue().splitlines()
    assert lines[0].endswith("run abc123: 2 scene(s)") and lines[0].startswith("[0:00:0")
    text = "\n".join(lines)
    for stage in ("load", "views", "splat", "render", "detect", "post", "eval"):
        assert f"scene 0000: {stage}" in text
    assert text.count("scene 0000: post") == 1  # the three branches are one stage group
    assert "scene 0000 finished — scenes 1/2 finished · elapsed 0:00:0" in text and "left" in text
    assert "scene 0001 FAILED in detect: ValueError: a bad cloud — scenes 2/2 finished, 1 failed" in text
    assert "second line" not in text
    assert lines[-1].startswith("[") and "done — scenes 2/2 finished, 1 failed" in lines[-1]


def test_live_display_shows_the_state_and_the_failed_stage():
    out = io.StringIO()
    obs = TerminalProgress(out, live=True)
    obs.run_started("abc123", ["0000", "0001"])
    obs.stage_started("0000", "splat")
    obs.stage_started("0001", "post-raw")
    obs.stage_started("0001", "post-nms")
    table = _render_text(obs)
    assert "scenes 0/2 finished" in table and "known after the first scene" in table
    assert "0000" in table and "splat" in table and "post ×2" in table
    obs.stage_finished("0000", "splat")
    obs.scene_finished("0000", "splat: RuntimeError: diverged")
    obs.scene_finished("0001", None)
    obs.run_finished()
    text = out.getvalue()
    assert "scene 0000 failed in splat: RuntimeError: diverged" in text
    assert "scenes 2/2 finished, 1 failed" in text


def _render_text(obs) -> str:
    from rich.console import Console

    c = Console(file=io.StringIO(), width=120)
    c.print(obs._render())
    return c.file.getvalue()


def test_estimate_left_is_elapsed_per_finished_scene_times_scenes_left():
    st = RunState()
    st.total = 4
    assert st.eta() is None
    st.t0 -= 60.0  # one minute in
    st.done = ["0000"]
    assert 179.0 < st.eta() < 181.5  # 60 s per scene, 3 scenes left


def test_the_flow_reports_to_the_current_observer_only_while_observing():
    seen = []

    class Recorder(progress.RunObserver):
        def stage_started(self, scene, stage):
            seen.append((scene, stage))

    with progress.observing(Recorder()):
        progress.current().stage_started("0000", "load")
    progress.current().stage_started("0000", "views")  # the no-op observer again
    assert seen == [("0000", "load")]
