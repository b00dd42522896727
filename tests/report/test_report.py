"""tread report: the folder's structure on a run of the sample data (one episode failed on purpose),
bad input, and the pages in a real headless Chromium (Debian's chromium, installed by
scripts/setup.sh): no console errors, film strip and plots rendered, previews load, a screenshot
that is not blank."""

from __future__ import annotations

import io
import json
import re
import shutil
from pathlib import Path

import av
import numpy as np
import pytest
from conftest import ShiftedTruth
from PIL import Image
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import read_labels
from tread_local.report.media import MediaSettings, preview_indices
from tread_local.testing.headless_chromium import Chromium

FAILED, REPAIRED = 2, 1


class Reviewed(ShiftedTruth):
    """tests/eval/test_eval.py's stand-in VLM (the true plan, boundaries 0.2 s late, three paraphrases),
    except that episode FAILED's segmentation is never valid JSON and one paraphrase of episode
    REPAIRED repeats its label (dropped: a repair to show)."""

    def _text(self, request):
        if request.id.startswith(f"segment/{FAILED}/"):
            return "not json"
        text = super()._text(request)
        if request.id.startswith(f"diversify/{REPAIRED}/0"):
            answer = json.loads(text)
            answer["paraphrases"][0] = self.truth[REPAIRED].segments[0].label
            text = json.dumps(answer)
        return text


@pytest.fixture(scope="module")
def run(sample_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "run"
    relabel(
        load_config(None, {"dataset": str(sample_dataset), "output": str(out)}),
        make_backend=lend(Reviewed(sample_dataset)),
        export=False,
    )
    return out


def _report(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(app, ["report", *args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def report(sample_dataset, run) -> Path:
    code, _, err = _report("--dataset", str(sample_dataset), "--output", str(run))
    assert code == 0, err
    assert "report: " in err and "4 episodes" in err
    return run / "report"


def _refs(html: str, tag: str, attr: str) -> list[str]:
    return re.findall(rf"<{tag}\b[^>]*\b{attr}=\"([^\"]+)\"", html)


def test_report_structure(report, run):
    records = read_labels(run / "labels.jsonl")
    assert records[FAILED].status == "failed" and sum(r.status == "done" for r in records.values()) == 3
    index = (report / "index.html").read_text()
    rows = json.loads(
        (report / "episodes.js").read_text().removeprefix("window.TREAD_EPISODES = ").rstrip().removesuffix(";")
    )
    assert [r["i"] for r in rows] == sorted(records) and rows[FAILED]["status"] == "failed"
    for img in _refs(index, "img", "src"):
        assert (report / img).is_file(), img  # the plots
    assert {Path(p).name for p in _refs(index, "img", "src")} == {"boundary_error.svg", "segments_per_episode.svg"}
    assert '<script src="http' not in index and "<link" not in index  # nothing from a network
    for i, rec in records.items():
        page = report / "episodes" / f"episode_{i:06d}.html"
        html = page.read_text()
        for ref in (
            _refs(html, "img", "src")
            + _refs(html, "img", "data-preview")
            + _refs(html, "video", "src")
            + _refs(html, "video", "poster")
        ):
            assert (page.parent / ref).resolve().is_file(), (page, ref)
        stills, previews = _refs(html, "img", "src"), _refs(html, "img", "data-preview")
        assert len(previews) == len(stills) and len(_refs(html, "video", "src")) == 1
        if rec.status == "done":
            assert len(stills) == len(rec.segments) >= 2
            rows_shown = re.findall(r'<span class="name">([^<]+)</span>', html)
            assert (
                {"predicted", "as answered", "ground truth"}
                <= set(rows_shown)
                <= {"predicted", "as answered", "VLM+refine", "ground truth"}
            )
            for s in rec.segments:
                assert s.label in html and all(p in html for p in s.paraphrases)
        else:  # the failure, its stage and reason; one still and preview of the whole episode
            assert 'id="failure"' in html and "failed at stage segment" in html and len(stills) == 1
            assert "segment answer invalid" in html
        assert (report / rows[i]["img"]).is_file()
    repaired = (report / "episodes" / f"episode_{REPAIRED:06d}.html").read_text()
    assert "dropped_paraphrase" in repaired and "none: every answer was used as given" not in repaired
    record = json.loads((report / "eval.json").read_text())
    assert record["episodes"]["evaluated"] == 3 and "kinem. n=true" in index and "fidelity" in index
    assert record["methods"]["vlm"]["boundary_error_frames"] == pytest.approx(
        2.0
    )  # tread eval's numbers: 0.2 s late at 10 fps
    assert ">2.00<" in index
    assert json.loads((report / "report.json").read_text())["episodes"] == 4


def test_previews_are_small_browser_playable_h264(report, run):
    rec = next(r for r in read_labels(run / "labels.jsonl").values() if r.status == "done")
    settings = MediaSettings()
    for k, s in enumerate(rec.segments):
        path = report / "media" / f"episode_{rec.episode_index:06d}" / f"s{k:02d}.mp4"
        with av.open(str(path)) as c:
            v = c.streams.video[0]
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(v)]
            assert (v.codec_context.name, v.pix_fmt) == ("h264", "yuv420p")
            assert max(v.width, v.height) <= settings.preview_max_side and v.width % 2 == v.height % 2 == 0
            assert (
                len(frames)
                == len(preview_indices(s.start_frame, s.end_frame, rec.fps, settings)[0])
                <= settings.preview_max_frames
            )
            assert float(v.average_rate) <= settings.preview_max_fps + 1e-6
        assert path.stat().st_size < 100_000
    assert preview_indices(0, 1000, 30.0, settings) == (list(range(0, 1000, 17)), 17)  # 60 frames at most
    assert preview_indices(5, 25, 30.0, settings)[1] == 3  # 10 fps at most


def test_rebuilding_replaces_the_report_atomically(sample_dataset, run, tmp_path):
    dest = tmp_path / "rep"
    for _ in range(2):
        code, _, err = _report(
            "--dataset", str(sample_dataset), "--output", str(run), "-r", str(dest), "--no-paraphrases", "--no-previews"
        )
        assert code == 0, err
    assert not list(dest.rglob("*.mp4")) and (dest / "index.html").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]  # no staging folder left behind


def test_without_ground_truth_and_with_a_broken_video(sample_dataset, run, tmp_path):
    copy = tmp_path / "sample"
    shutil.copytree(sample_dataset, copy)
    (copy / "ground_truth.jsonl").unlink()
    code, _, err = _report(
        "--dataset", str(copy), "--output", str(run), "-r", str(tmp_path / "plain"), "--no-paraphrases"
    )
    assert code == 0, err
    index = (tmp_path / "plain" / "index.html").read_text()
    assert "No ground truth given or found" in index and 'id="metrics"' not in index
    assert json.loads((tmp_path / "plain" / "eval.json").read_text())["ground_truth"] is None
    for video in (copy / "videos").rglob("*.mp4"):
        video.write_bytes(video.read_bytes()[:200])  # truncated: no frame decodes
    code, _, err = _report(
        "--dataset", str(copy), "--output", str(run), "-r", str(tmp_path / "broken"), "--no-paraphrases"
    )
    assert code == 0, err  # the labels are still worth reviewing; each episode says why it has no pictures
    assert err.count("no pictures:") == 4
    page = (tmp_path / "broken" / "episodes" / "episode_000000.html").read_text()
    assert 'id="media-error"' in page and "<img" not in page and "grasp" in page


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--output", "{tmp}/nothing"], r"no dataset"),
        (["--dataset", "{dataset}", "--output", "{tmp}/nothing"], r"nothing/labels.jsonl: no labels.jsonl"),
        (["--dataset", "{tmp}/missing", "--output", "{run}"], r"missing: dataset folder or file does not exist"),
        (["--dataset", "{dataset}", "--output", "{run}", "-r", "{run}"], r"exists and is not a tread report"),
    ],
)
def test_bad_input_is_a_one_line_error(sample_dataset, run, tmp_path, args, message):
    args = [a.format(tmp=tmp_path, dataset=sample_dataset, run=run) for a in args]
    code, out, err = _report(*args, "--no-paraphrases")
    assert code == 2 and out == "" and err.strip().count("\n") == 0, err
    assert re.search(message, err), err
    assert (run / "labels.jsonl").is_file()  # -o pointing at the run folder did not replace it


# --- a real browser -------------------------------------------------------------------------------

CHECKS = """(async () => {
  const settle = (el, ok, bad) => new Promise(r => { el.addEventListener(ok, () => r(true), {once: true}); \
el.addEventListener(bad, () => r(false), {once: true}); });
  const imgs = Array.from(document.images);
  imgs.forEach(i => { i.loading = "eager"; });
  await Promise.all(imgs.map(i => i.complete ? true : settle(i, "load", "error")));
  const videos = Array.from(document.querySelectorAll("video"));
  await Promise.all(videos.map(v => v.readyState >= 1 ? true : settle(v, "loadedmetadata", "error")));
  return {
    images: imgs.map(i => [i.getAttribute("src"), i.naturalWidth]),
    videos: videos.map(v => [v.getAttribute("src"), v.readyState, v.videoWidth, v.duration]),
    rows: document.querySelectorAll("#episodes tbody tr").length,
  };
})()"""


PLAY = """(async () => {
  const img = document.querySelectorAll("img.still[data-preview]")[%d], v = document.getElementById("preview");
  const loaded = new Promise(r => { v.addEventListener("loadedmetadata", () => r(true), {once: true}); \
v.addEventListener("error", () => r(false), {once: true}); });
  img.click();
  await loaded;
  return [v.currentSrc, v.readyState, v.videoWidth];
})()"""


def _variance(png: bytes) -> float:
    return float(np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64).var())


@pytest.fixture(scope="module")
def browser():
    b = Chromium()
    yield b
    b.close()


def test_pages_render_in_headless_chromium(browser, report, tmp_path):
    browser.open(report / "index.html")
    seen = browser.evaluate(CHECKS)
    assert seen["rows"] == 4
    assert len(seen["images"]) == 2 + 4 and all(w > 0 for _, w in seen["images"]), seen  # 2 plots, 4 thumbnails
    browser.evaluate(
        "document.getElementById('f-status').value = 'failed'; document.getElementById('f-status').dispatchEvent(new "
        "Event('change'))"
    )
    assert browser.evaluate("document.querySelectorAll('#episodes tbody tr').length") == 1
    shot = browser.screenshot()
    (tmp_path / "overview.png").write_bytes(shot)
    assert _variance(shot) > 50.0

    browser.open(report / "episodes" / "episode_000000.html")
    seen = browser.evaluate(CHECKS)
    assert len(seen["images"]) >= 2 and all(w > 0 for _, w in seen["images"]), seen  # the film strip
    assert seen["videos"] and all(
        state >= 1 and width > 0 and duration > 0 for _, state, width, duration in seen["videos"]
    ), seen
    assert browser.evaluate("document.querySelectorAll('#timeline .seg').length") >= 6
    # one click on each still loads (and plays) that segment's preview
    for k in range(len(seen["images"])):
        src, state, width = browser.evaluate(PLAY % k)
        assert src.endswith(f"/s{k:02d}.mp4") and state >= 1 and width > 0, (k, src, state)
    shot = browser.screenshot()
    (tmp_path / "episode.png").write_bytes(shot)
    assert _variance(shot) > 50.0

    browser.open(report / "episodes" / f"episode_{FAILED:06d}.html")
    assert browser.evaluate("document.getElementById('failure').textContent").startswith("failed at stage segment")
    assert browser.errors() == []
