"""``report.html``: one self-contained page with the run's configuration, Table I as
``jaxvs evaluate`` prints it, the success rate of each part, and every figure; text from the
summary escaped; every image shown by a real browser (headless Chromium).

The summary is made the way :func:`jaxvs.evaluation.evaluate` makes it (its
``summarize_scores`` on per-trial scores, here random ones), with the settings ``jaxvs evaluate``
adds; one test runs the command itself on a tiny evaluation.
"""

from __future__ import annotations

import base64
import contextlib
import html.parser
import io
import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from jaxvs import cli, evaluation, report
from tests.helpers import require_apt

PARTS = ["gear", "pipe<2>"]  # a part named by a file's stem may hold any character
CONDITIONS = ["normal", "adverse"]
METHODS = ["ibvs", "pbvs", "ekf"]
TRIALS = 12
NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def make_summary(methods=METHODS, seed: int = 0) -> dict:
    """A summary of random per-trial outcomes, nested parts x conditions x trials."""
    rng = np.random.default_rng(seed)
    B = len(PARTS) * len(CONDITIONS) * TRIALS
    object_id = np.repeat(np.arange(len(PARTS)), len(CONDITIONS) * TRIALS)
    adverse = np.tile(np.repeat([False, True], TRIALS), len(PARTS))
    per_trial = {}
    for k, m in enumerate(methods):
        success = rng.random(B) < 0.5 + 0.15 * k
        per_trial[m] = dict(
            success=success, success_camera=success & (rng.random(B) < 0.9),
            te=rng.uniform(1e-4, 5e-3, B), re=rng.uniform(1e-3, 3e-2, B),
            lr=rng.uniform(1.0, 1.6, B), converged=success | (rng.random(B) < 0.2),
            pearson_unc=rng.uniform(-1, 1, B), teach_ok=np.ones(B, bool),
        )  # fmt: skip
    summary = {
        "objects": PARTS, "conditions": CONDITIONS, "trials": TRIALS, "te_max": 0.01,
        "re_max_deg": 5.0, "reachable": {"normal": 1.0, "adverse": 0.875},
        "start_not_in_view": {"normal": 0, "adverse": 2},
    }  # fmt: skip
    summary["results"] = evaluation.summarize_scores(
        per_trial, object_id, adverse, PARTS, CONDITIONS
    )
    summary.update(
        seed=7, world="free", detector="synthetic", refine=None, persistent=0.0, steps=300,
        v_tol_lin=5e-3, desired="given", gain=1.0, seconds=12.5,
    )  # fmt: skip
    return json.loads(json.dumps(summary))  # as summary.json holds it


def write_figures(folder, n: int = 3) -> list[tuple[str, str]]:
    """``n`` small PNGs of distinct sizes under ``folder``, with captions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    for i in range(n):
        fig, ax = plt.subplots(figsize=(3 + i, 2))
        ax.plot([0, 1], [0, i])
        path = str(folder / f"figure{i}.png")
        fig.savefig(path, dpi=50)
        plt.close(fig)
        out.append((path, f"caption {i} of <{PARTS[1]}>"))
    return out


class Page(html.parser.HTMLParser):
    """The parts of a report the tests read: tables by id (rows of cell texts, the header
    first), images' attributes, headings, and the tags and URLs used."""

    def __init__(self, text: str):
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.images: list[dict] = []
        self.headings: list[str] = []
        self.tags: set[str] = set()
        self.urls: list[str] = []
        self._table = self._row = self._cell = self._heading = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.add(tag)
        self.urls += [v for k, v in attrs if k in ("src", "href") and v]
        if tag == "table":
            self._table = self.tables.setdefault(a.get("id", f"table{len(self.tables)}"), [])
        elif tag == "tr" and self._table is not None:
            self._row = []
            self._table.append(self._row)
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []
        elif tag == "img":
            self.images.append(a)
        elif tag in ("h1", "h2", "h3"):
            self._heading = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "table":
            self._table = self._row = None
        elif tag in ("h1", "h2", "h3") and self._heading is not None:
            self.headings.append("".join(self._heading).strip())
            self._heading = None

    def handle_data(self, data):
        for part in (self._cell, self._heading):
            if part is not None:
                part.append(data)


@pytest.fixture(scope="module")
def summary():
    return make_summary()


@pytest.fixture(scope="module")
def written(summary, tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    figures = write_figures(out)
    path = report.write_report(summary, figures, str(out))
    return out, figures, path, open(path, encoding="utf-8").read()


def printed_rows(summary, cond: str) -> dict[str, str]:
    """``{method: its row}`` of ``cond``'s block in :func:`jaxvs.evaluation.format_table`."""
    lines = evaluation.format_table(summary).splitlines()
    start = lines.index(next(line for line in lines if line.startswith(f"{cond} conditions")))
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("  ") or line.startswith("  per-object"):
            break
        rows[line.split()[0]] = line
    return rows


def test_the_report_is_written_under_the_folder_as_report_html(written):
    out, _, path, _ = written
    assert path == str(out / "report.html")


@pytest.mark.parametrize("cond", CONDITIONS)
def test_table_one_has_every_number_format_table_prints(written, summary, cond):
    table = Page(written[3]).tables[f"table1-{cond}"]
    head, rows = table[0], {r[0]: r for r in table[1:]}
    assert head[:7] == ["method", "trials", "SR % [95 % CI]", "SR cam % [95 % CI]", "TE (mm)",
                        "RE (deg)", "LR"]  # fmt: skip
    assert "McNemar p vs ekf" in head[7]
    for m, line in printed_rows(summary, cond).items():
        printed = NUMBER.findall(line.split(None, 1)[1])
        shown = NUMBER.findall(" ".join(rows[m][2:]))
        assert shown == printed, m
        assert rows[m][1] == str(summary["results"][cond][m]["n_trials"])


def test_the_success_rate_of_a_method_reads_as_printed(written, summary):
    s = summary["results"]["adverse"]["pbvs"]
    row = next(r for r in Page(written[3]).tables["table1-adverse"] if r[0] == "pbvs")
    lo, hi = s["sr_ci"]
    assert row[2] == f"{100 * s['sr']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def test_the_reference_has_no_mcnemar_p_of_its_own(written):
    for cond in CONDITIONS:
        rows = {r[0]: r for r in Page(written[3]).tables[f"table1-{cond}"][1:]}
        assert rows["ekf"][7] == ""
        assert re.fullmatch(r"\S+ / \S+", rows["ibvs"][7])


def test_without_ekf_there_is_no_mcnemar_column(tmp_path):
    page = Page(report.render(make_summary(methods=["ibvs", "pbvs"])))
    assert not any("McNemar" in h for h in page.tables["table1-normal"][0])


@pytest.mark.parametrize("cond", CONDITIONS)
def test_per_part_rows_give_each_parts_success_rate(written, summary, cond):
    table = Page(written[3]).tables[f"per-part-{cond}"]
    assert table[0] == ["part", *METHODS]
    assert [r[0] for r in table[1:]] == PARTS
    for row in table[1:]:
        for m, cell in zip(METHODS, row[1:], strict=True):
            o = summary["results"][cond][m]["per_object"][row[0]]
            assert cell == f"{100 * o['sr']:.0f} ({o['n_success']}/{o['n_trials']})"


def test_the_configuration_names_the_run(written):
    rows = dict(r for r in Page(written[3]).tables["config"][1:])
    assert rows["parts"] == ", ".join(PARTS)
    assert rows["methods"] == ", ".join(METHODS)
    assert rows["conditions"] == "normal, adverse"
    assert rows["trials per part and condition"] == str(TRIALS)
    assert rows["detector"] == "synthetic" and rows["world"] == "free"
    assert rows["seed"] == "7" and rows["wall time (s)"] == "12.5"
    assert rows["camera-pose rule: TE below (mm)"] == "10"


def test_settings_the_report_does_not_know_are_shown_too(summary):
    extra = dict(summary, user_parts={"pipe<2>": {"path": "/parts/pipe<2>.stl", "units": "mm"}},
                 note="a <b>run</b>")  # fmt: skip
    text = report.render(extra)
    rows = dict(r for r in Page(text).tables["config"][1:])
    assert json.loads(rows["user_parts: pipe<2>"]) == extra["user_parts"]["pipe<2>"]
    assert rows["note"] == "a <b>run</b>" and "<b>run" not in text


def test_the_conditions_notes_say_what_the_table_cannot(written):
    text = written[3]
    assert "The arm reaches 87.5 % of the initial poses." in text
    assert "2 trials start with keypoints out of view." in text


def test_one_image_per_figure_in_order_embedding_its_png(written):
    _, figures, _, text = written
    images = Page(text).images
    assert len(images) == len(figures) == text.count("<img")
    for img, (path, _) in zip(images, figures, strict=True):
        prefix = "data:image/png;base64,"
        assert img["src"].startswith(prefix)
        assert base64.b64decode(img["src"][len(prefix) :]) == open(path, "rb").read()


def test_a_part_name_and_a_caption_are_escaped(written):
    text = written[3]
    assert "pipe<2>" not in text
    assert "pipe&lt;2&gt;" in text
    assert "caption 0 of &lt;pipe&lt;2&gt;&gt;" in text
    assert "jaxvs evaluate: gear, pipe<2>" in Page(text).headings  # read back, the name itself


def test_the_page_needs_no_network_and_runs_no_script(written):
    page = Page(written[3])
    assert not {"script", "link", "iframe"} & page.tags
    assert all(u.startswith("data:") for u in page.urls)


def test_a_report_without_figures_says_so(tmp_path, summary):
    path = report.write_report(summary, [], str(tmp_path / "new"))
    text = open(path, encoding="utf-8").read()
    assert "<img" not in text and "No figures" in text
    assert "table1-normal" in Page(text).tables


def test_bad_figures_and_summaries_are_errors_naming_the_argument(tmp_path, summary):
    with pytest.raises(ValueError, match="figures"):
        report.write_report(summary, [42], str(tmp_path))
    with pytest.raises(ValueError, match="figures"):
        report.write_report(summary, [str(tmp_path / "missing.png")], str(tmp_path))
    with pytest.raises(ValueError, match="summary"):
        report.write_report({"objects": PARTS}, [], str(tmp_path))


@pytest.fixture(scope="module")
def evaluate_cli(tmp_path_factory):
    """``jaxvs evaluate`` on one part, one method, one trial of a few steps, with and without
    figures: ``{with figures?: (exit code, output folder, stdout)}``."""
    runs = {}
    for plots in (True, False):
        out = tmp_path_factory.mktemp("evaluate")
        argv = ["evaluate", "--objects", "gear", "--methods", "ekf", "--conditions", "normal",
                "--trials", "1", "--steps", "20", "--world", "free", "--out", str(out), "--quiet"]  # fmt: skip
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = cli.main(argv + ([] if plots else ["--no-plots"]))
        runs[plots] = rc, out, buf.getvalue()
    return runs


@pytest.mark.slow
@pytest.mark.parametrize("plots", [True, False], ids=["figures", "no-plots"])
def test_evaluate_writes_the_report_and_prints_every_path(evaluate_cli, plots):
    rc, out, stdout = evaluate_cli[plots]
    assert rc == 0
    wrote = [line.split()[1] for line in stdout.splitlines() if line.startswith("wrote ")]
    pngs = [str(out / name) for name in ("episode.png", "trajectories.png", "uncertainty.png")]
    assert wrote == [str(out / "summary.json"), *(pngs if plots else []), str(out / "report.html")]
    page = Page((out / "report.html").read_text(encoding="utf-8"))
    assert len(page.images) == (3 if plots else 0)
    assert [r[0] for r in page.tables["per-part-normal"][1:]] == ["gear"]


def _chromium(*args, timeout=120) -> subprocess.CompletedProcess:
    cmd = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
           "--disable-dev-shm-usage", *args]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def test_a_browser_shows_every_image_of_the_report(written, tmp_path):
    """Headless Chromium loads ``report.html`` in a frame of a test page beside it (same folder,
    so the page may read the frame) that writes each image's ``naturalWidth`` into its DOM,
    read back with ``--dump-dom``; and takes a screenshot of the report itself."""
    require_apt(["chromium"], ["chromium"], "JAXVS_BROWSER", "the report's browser test")
    out, figures, page, _ = written
    probe = out / "probe.html"
    probe.write_text(
        '<!DOCTYPE html><html><body><iframe id="f" src="report.html"></iframe>'
        '<pre id="result">pending</pre><script>'
        'document.getElementById("f").onload = function () {'
        "  var imgs = this.contentDocument.images, r = [];"
        "  for (var i = 0; i < imgs.length; i++) r.push([imgs[i].complete, imgs[i].naturalWidth]);"
        '  document.getElementById("result").textContent = "RESULT" + JSON.stringify(r) + "END";'
        "};</script></body></html>"
    )
    done = _chromium("--allow-file-access-from-files", "--virtual-time-budget=10000",
                     "--dump-dom", probe.as_uri())  # fmt: skip
    found = re.search(r"RESULT(\[.*?\])END", done.stdout)  # not the script's own text
    assert found, f"no result in the page (exit {done.returncode}): {done.stderr[-800:]}"
    loaded = json.loads(found.group(1))
    assert len(loaded) == len(figures)
    assert all(complete and width > 0 for complete, width in loaded), loaded

    shot = tmp_path / "report.png"
    uri = Path(page).as_uri()
    done = _chromium(f"--screenshot={shot}", "--window-size=1280,2400", "--hide-scrollbars", uri)
    assert shot.exists(), f"no screenshot of {uri} (exit {done.returncode}): {done.stderr[-800:]}"
    from PIL import Image

    with Image.open(shot) as im:
        assert im.size == (1280, 2400)
        colours = im.convert("RGB").getcolors(maxcolors=1 << 16)
    assert colours is None or len(colours) > 10  # text and tables drawn, not a blank page
