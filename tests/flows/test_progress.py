"""What `nvsgrasp run` shows while a run goes (flows/progress.py): plain lines off a terminal, a live display on one."""

import io

from flows import progress
from flows.progress import RunState, TerminalProgress

PLANNED = 22  # two scenes × 11 stages (load, views, splat, render, detect, 3 posts, 3 evals)


def _drive(obs) -> None:
    """Two scenes as the flow's scheduler reports them: 0000 finishes, 0001 fails in detect. Each
    finished task is followed by the stage count (a failed scene counts all its 11 stages done)."""
    done = 0

    def finished(scene: str, stage: str, stages: int = 1) -> None:
        nonlocal done
        obs.stage_finished(scene, stage)
        done += stages
        obs.stages(done, PLANNED)

    obs.run_started("abc123", ["0000", "0001"])
    obs.stages(0, PLANNED)
    for scene in ("0000", "0001"):
        for stage in ("load", "views", "splat", "render", "detect"):
            obs.stage_started(scene, stage)
            if not (scene == "0001" and stage == "detect"):
                finished(scene, stage)
    for b in ("raw", "nms", "cluster"):
        obs.stage_started("0000", f"post-{b}")
    for b in ("raw", "nms", "cluster"):
        finished("0000", f"post-{b}")
        obs.stage_started("0000", f"eval-{b}")
        finished("0000", f"eval-{b}")
    obs.scene_finished("0000", None)
    finished("0001", "detect", stages=11 - 4)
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
    # each stage group's line carries the stages done so far: it moves before any scene finished
    assert "scene 0000: load — stages 0/22 (0 %)" in text and "scene 0000: detect — stages 4/22 (18 %)" in text
    assert "scene 0001: load — stages 5/22 (22 %)" in text and "scene 0000: post — stages 9/22 (40 %)" in text
    assert "scene 0000 finished — stages 15/22 (68 %) · scenes 1/2 finished · elapsed 0:00:0" in text
    assert "left" in text.split("scene 0000 finished")[1].splitlines()[0]
    assert "known after the first stage" not in text  # stages were done before the first scene finished
    assert ("scene 0001 FAILED in detect: ValueError: a bad cloud — stages 22/22 (100 %) · scenes 2/2 finished, "
            "1 failed") in text
    assert "second line" not in text
    assert lines[-1].startswith("[") and "done — stages 22/22 (100 %) · scenes 2/2 finished, 1 failed" in lines[-1]
    assert "left" not in lines[-1]


def test_live_display_shows_the_state_and_the_failed_stage():
    out = io.StringIO()
    obs = TerminalProgress(out, live=True)
    obs.run_started("abc123", ["0000", "0001"])
    obs.stages(0, 28)
    obs.stage_started("0000", "splat")
    obs.stage_started("0001", "post-raw")
    obs.stage_started("0001", "post-nms")
    table = _render_text(obs)
    assert "stages 0/28 (0 %) · scenes 0/2 finished" in table and "known after the first stage" in table
    assert "0000" in table and "splat" in table and "post ×2" in table
    obs.stage_finished("0001", "post-raw")
    obs.stages(9, 28)  # a stage finished, no scene did: the fraction and the estimate move
    table = _render_text(obs)
    assert "stages 9/28 (32 %) · scenes 0/2 finished" in table and "known after" not in table
    assert "left" in table and "post" in table
    obs.stage_finished("0000", "splat")
    obs.stages(23, 28)  # the failed scene's remaining stages count done
    obs.scene_finished("0000", "splat: RuntimeError: diverged")
    obs.stage_finished("0001", "post-nms")
    obs.stages(28, 28)
    obs.scene_finished("0001", None)
    obs.run_finished()
    text = out.getvalue()
    assert "scene 0000 failed in splat: RuntimeError: diverged" in text
    assert "stages 28/28 (100 %) · scenes 2/2 finished, 1 failed" in text


def _render_text(obs) -> str:
    from rich.console import Console

    c = Console(file=io.StringIO(), width=200)
    c.print(obs._render())
    return c.file.getvalue()


def test_estimate_left_is_elapsed_per_stage_done_times_stages_left():
    st = RunState()
    st.total, st.stages_planned = 4, 56
    assert st.eta() is None and "time left: known after the first stage" in st.headline()
    st.t0 -= 60.0  # one minute in
    st.stages_done = 10  # no scene finished yet: the estimate is there all the same
    assert 275.0 < st.eta() < 277.5  # 6 s per stage, 46 stages left
    assert st.headline().startswith("stages 10/56 (17 %) · scenes 0/4 finished · elapsed 0:01:00 · ~0:04:3")
    st.done = ["0000"]
    st.stages_done = 14
    assert 179.0 < st.eta() < 181.5  # 60 s for 14 stages, 42 left
    st.unit = "scene runs"
    assert st.headline().startswith("stages 14/56 (25 %) · scene runs 1/4 finished · elapsed 0:01:00 · ~0:03:0")
    st.stages_done = 56
    assert st.headline().endswith("· elapsed 0:01:00")  # all done: no estimate


def test_the_flow_reports_to_the_current_observer_only_while_observing():
    seen = []

    class Recorder(progress.RunObserver):
        def stage_started(self, scene, stage):
            seen.append((scene, stage))

    with progress.observing(Recorder()):
        progress.current().stage_started("0000", "load")
    progress.current().stage_started("0000", "views")  # the no-op observer again
    assert seen == [("0000", "load")]
