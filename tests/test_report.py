"""Animations and reports: drawn from the result alone, consistent with its physics, and a
page that loads in a real (headless) browser with its animation."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_drawn_and_reported

from coopmpc import build, load_scenario, simulate
from coopmpc.analysis.animation import animate, ffmpeg_path, frame_indices
from coopmpc.analysis.report import report
from coopmpc.cli import main

PAPER = ["paper-1", "paper-1-as-printed", "paper-2"]


@pytest.fixture(scope="module")
def paper_1_run(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("paper-1")
    simulate(build(load_scenario("paper-1")), solver="rti", duration=1.0, out_dir=folder)
    return folder


@pytest.mark.parametrize("name", PAPER)
def test_every_paper_scenario_is_drawn_and_reported(name, tmp_path):
    result = simulate(build(load_scenario(name)), duration=0.3, out_dir=tmp_path)
    assert_drawn_and_reported(result, tmp_path)


def test_the_links_drawn_are_rigid_along_the_run(paper_1_run):
    """paper-1's arms: mount -> shoulder -> elbow -> end-effector, every joint revolute, so
    the distances between consecutive link frames stay those of the arm (0.2, 1, 1 m)."""
    from coopmpc.result import load_result

    result = load_result(paper_1_run)
    start = 0
    for count in result.meta["link_counts"]:
        pts = result.link_points[:, start : start + count]
        start += count
        lengths = np.linalg.norm(np.diff(pts, axis=1), axis=2)
        moving = lengths[:, lengths.max(axis=0) > 0]  # frames at one place (fixed joints) skipped
        assert np.allclose(moving, moving[0], atol=1e-9)
        assert np.allclose(sorted(moving[0]), [0.2, 1.0, 1.0], atol=1e-9)


def test_frames_are_spread_in_time_and_bounded(rng):
    t = np.cumsum(rng.uniform(0.001, 0.02, 2000))
    for fps, seconds, until in [(15, 15.0, None), (4, 1.0, None), (10, 3.0, t[900]), (30, 600.0, None)]:
        k = frame_indices(t, fps, seconds, until)
        assert k[0] == 0 and np.all(np.diff(k) > 0)
        assert len(k) <= max(2, fps * seconds)
        assert t[k[-1]] == pytest.approx(t[-1] if until is None else until, abs=0.03)
    assert len(frame_indices(t[:5], 15, 15.0)) == 5  # a short run: every point


@pytest.mark.skipif(ffmpeg_path() is None, reason="MP4 needs imageio-ffmpeg (the video extra)")
def test_an_mp4_has_the_frames_chosen(paper_1_run):
    import imageio_ffmpeg

    from coopmpc.result import load_result

    result = load_result(paper_1_run)
    for view in ("top", "3d"):
        clip = animate(result, paper_1_run / f"clip_{view}.mp4", view=view, fps=8, seconds=1.0)
        frames, _ = imageio_ffmpeg.count_frames_and_secs(str(clip))
        assert frames == len(frame_indices(result.t, 8, 1.0))


def test_bad_animation_requests_name_the_fix(paper_1_run):
    from coopmpc.result import load_result

    result = load_result(paper_1_run)
    with pytest.raises(ValueError, match=r"\.mp4 or \.gif"):
        animate(result, paper_1_run / "clip.avi")
    with pytest.raises(ValueError, match="top, 3d"):
        animate(result, paper_1_run / "clip.gif", view="side")


def test_the_cli_animates_and_reports(paper_1_run, capsys):
    assert main(["animate", str(paper_1_run), "--format", "gif", "--fps", "4", "--seconds", "1"]) == 0
    assert (paper_1_run / "animation_top.gif").exists()
    assert main(["report", str(paper_1_run), "--animation", "none"]) == 0
    page = (paper_1_run / "report.html").read_text()
    assert "NOT OK" in page and "did not reach the goal" in page  # 1 s: not there, and it says so


def _browser() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return name
    pytest.skip("no Chromium to test the report in (apt-get install chromium)")


def _open_in_browser(page: Path, tmp_path: Path) -> str:
    """The page's DOM after its scripts ran in headless Chromium (a screenshot next to it)."""
    base = [_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000"]
    base.append(f"--user-data-dir={tmp_path / 'chromium'}")
    shot = page.with_suffix(".png")
    subprocess.run(
        [*base, "--window-size=1200,2000", f"--screenshot={shot}", page.as_uri()],
        capture_output=True,
        timeout=120,
        check=True,
    )
    assert shot.stat().st_size > 10_000
    return subprocess.run(
        [*base, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120, check=True
    ).stdout


def test_the_run_report_loads_in_a_browser_with_its_animation(paper_1_run, tmp_path):
    page = report(paper_1_run, animation="mp4" if ffmpeg_path() else "gif")
    dom = _open_in_browser(page, tmp_path)
    body = re.search(r"<body[^>]*>", dom).group(0)
    assert 'data-animation="loaded"' in body and 'data-errors=""' in body, body
    for heading in ("The run", "Metrics", "Figures", "Scenario"):
        assert f"<h2>{heading}</h2>" in dom


def test_the_campaign_report_links_its_worst_cases_and_loads(tmp_path):
    pytest.importorskip("dask.distributed")
    from coopmpc.campaign import SweepSpec, run_campaign

    spec = SweepSpec.model_validate(
        {
            "scenario": "paper-1",
            "solver": "rti",
            "duration": 0.3,
            "keep": True,
            "axes": [{"field": "plant.object.mass", "values": [0.36, 0.44]}],
        }
    )
    out = tmp_path / "campaign"
    run_campaign(spec, tmp_path, out, workers=1, progress=False)
    page = report(out, animation="gif")
    html = page.read_text()
    for case in ("00000", "00001"):  # 0.3 s: neither reached, both linked to their reports
        assert f'<a href="runs/{case}/report.html">{case}</a>' in html
        assert (out / "runs" / case / "report.html").exists()
    body = re.search(r"<body[^>]*>", _open_in_browser(page, tmp_path)).group(0)
    assert 'data-errors=""' in body and 'data-animation="none"' in body, body
