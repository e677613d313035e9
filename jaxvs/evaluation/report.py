"""One HTML page of an evaluation: its configuration, Table I, per-part success rates, figures.

``jaxvs evaluate`` writes it as ``report.html`` beside ``summary.json`` and the figures. The page
is self-contained: no script, no style sheet or font from the network, and the figures embedded
as base64 ``data:`` URIs rather than referenced by relative path, so the one file can be copied
out of the results folder (a CI artifact, an attachment) and still shows every figure; the PNGs
stay beside it for other use. The cost is size: about 4/3 of the PNGs' bytes.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
from collections.abc import Mapping, Sequence

__all__ = ["write_report", "render", "FILE"]

FILE = "report.html"
"""The report's file name under the output folder."""

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 72em; padding: 0 1em;
       color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
td { white-space: nowrap; }
th { background: #f2f2f2; }
td:first-child, th:first-child { text-align: left; }
table.config td, table.config th { text-align: left; }
p.note { color: #555; margin: 0.2em 0; }
figure { margin: 1.5em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { color: #444; font-size: 0.95em; margin-top: 0.3em; }
"""

# Configuration keys of the summary (jaxvs evaluate's), in the order shown: label, formatter.
_CONFIG = (
    ("objects", "parts", lambda v: ", ".join(map(str, v))),
    ("conditions", "conditions", lambda v: ", ".join(map(str, v))),
    ("trials", "trials per part and condition", str),
    ("detector", "detector", str),
    ("refine", "keypoint refinement (network detector)", str),
    ("persistent", "persistent fraction of keypoint noise", str),
    ("world", "world", str),
    ("seed", "seed", str),
    ("steps", "step cap (frames)", str),
    ("gain", "control gain (1/s)", str),
    ("v_tol_lin", "stop tolerance on |v_p| (m/s)", str),
    ("desired", "desired pose", str),
    ("te_max", "camera-pose rule: TE below (mm)", lambda v: f"{1000 * v:g}"),
    ("re_max_deg", "camera-pose rule: RE below (deg)", lambda v: f"{v:g}"),
    ("run_objects", "parts run (a shard)", lambda v: ", ".join(map(str, v))),
    ("seconds", "wall time (s)", str),
)
# Keys that are results, shown in their own sections.
_RESULTS = {"results", "reachable", "start_not_in_view"}


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _text(value) -> str:
    """A setting as text: a list joined by commas, a mapping as JSON, else ``str``."""
    if isinstance(value, list | tuple):
        return ", ".join(map(str, value))
    if isinstance(value, Mapping):
        return json.dumps(value, sort_keys=True, default=str)
    return str(value)


def _rate(p, ci) -> str:
    """``"87.8 [80.1, 92.3]"``: a rate and its interval in %, as ``format_table`` prints them."""
    if p is None or ci is None:
        return "n/a"
    return f"{100 * p:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def _pm(mean, std, scale: float = 1.0) -> str:
    if mean is None:
        return "n/a"
    return f"{mean * scale:.2f} ± {std * scale:.2f}" if std is not None else f"{mean * scale:.2f}"


def _methods(summary) -> list[str]:
    seen: list[str] = []
    for res in summary.get("results", {}).values():
        seen += [m for m in res if m not in seen]
    return seen


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], **attrs) -> str:
    """A table of escaped text cells; ``attrs`` its HTML attributes (``cls`` for ``class``)."""
    at = "".join(f' {"class" if k == "cls" else k}="{_e(v)}"' for k, v in attrs.items())
    out = [
        f"<table{at}>",
        "<thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr></thead>",
    ]
    out.append("<tbody>")
    for row in rows:
        out.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _config(summary) -> str:
    rows = [("methods", ", ".join(_methods(summary)))]
    known = {k for k, _, _ in _CONFIG}
    for key, label, fmt in _CONFIG:
        if key in summary and summary[key] is not None:
            rows.append((label, fmt(summary[key])))
    for key, value in summary.items():  # whatever else a caller recorded, e.g. user_parts
        if key in known or key in _RESULTS:
            continue
        if isinstance(value, Mapping):
            rows += [(f"{key}: {k}", _text(v)) for k, v in value.items()]
        else:
            rows.append((key, _text(value)))
    return "<h2>Configuration</h2>\n" + _table(
        ("setting", "value"), rows, cls="config", id="config"
    )


def _reference(results) -> str | None:
    for res in results.values():
        for s in res.values():
            for k in s:
                if k.startswith("mcnemar_vs_"):
                    return k[len("mcnemar_vs_") :]
    return None


def _notes(summary, cond: str, res) -> list[str]:
    notes = []
    r = summary.get("reachable", {}).get(cond, 1.0)
    if r < 1.0:
        notes.append(f"The arm reaches {100 * r:.1f} % of the initial poses.")
    n_out = summary.get("start_not_in_view", {}).get(cond, 0)
    if n_out:
        notes.append(f"{n_out} trial{'s' * (n_out != 1)} start with keypoints out of view.")
    failed = {m: s["teach_failed"] for m, s in res.items() if s.get("teach_failed")}
    if failed:
        notes.append(
            "Teach-by-showing found no pose (episode aborted, counted as failure): "
            + ", ".join(f"{m} {n} trial{'s' * (n != 1)}" for m, n in failed.items())
            + "."
        )
    return notes


def _table_one(summary) -> str:
    results = summary.get("results", {})
    ref = _reference(results)
    out = ["<h2>Table I</h2>"]
    rule = ""
    if "te_max" in summary and "re_max_deg" in summary:
        rule = (
            f" SR cam: the camera-pose rule (TE below {1000 * summary['te_max']:g} mm and RE "
            f"below {summary['re_max_deg']:g} deg)."
        )
    out.append(
        '<p class="note">SR: success rate (final velocity near zero and ADD below 10 % of the '
        f"part's diameter) with its 95 % Wilson interval.{_e(rule)} TE, RE, LR: final "
        "translation error, rotation error and path length ratio, mean ± std over the "
        "successful trials."
        + (f" McNemar p: exact paired test against {_e(ref)} on the same trials." if ref else "")
        + "</p>"
    )
    head = ["method", "trials", "SR % [95 % CI]", "SR cam % [95 % CI]", "TE (mm)", "RE (deg)", "LR"]
    if ref:
        head.append(f"McNemar p vs {ref} (SR / SR cam)")
    for cond, res in results.items():
        out.append(f"<h3>{_e(cond)} conditions</h3>")
        out += [f'<p class="note">{_e(n)}</p>' for n in _notes(summary, cond, res)]
        rows = []
        for m, s in res.items():
            row = [
                m,
                str(s.get("n_trials", "")),
                _rate(s["sr"], s["sr_ci"]),
                _rate(s.get("sr_camera"), s.get("sr_camera_ci")),
                _pm(s["te_mean"], s["te_std"], 1000.0),
                _pm(s["re_mean"], s["re_std"], 180.0 / math.pi),
                _pm(s["lr_mean"], s["lr_std"]),
            ]
            if ref:
                test = s.get(f"mcnemar_vs_{ref}", {})
                row.append(
                    " / ".join(
                        f"{test[k]['p']:.3g}" if k in test else "n/a"
                        for k in ("success", "success_camera")
                    )
                    if test
                    else ""
                )
            rows.append(row)
        out.append(_table(head, rows, id=f"table1-{cond}"))
    return "\n".join(out)


def _per_part(summary) -> str:
    out = [
        "<h2>Success rate per part</h2>",
        '<p class="note">SR % (successes / trials) of each part, per condition.</p>',
    ]
    parts = list(summary.get("objects", []))
    for cond, res in summary.get("results", {}).items():
        methods = list(res)
        rows = []
        for part in parts:
            row = [part]
            for m in methods:
                o = res[m].get("per_object", {}).get(part)
                if o is None or o["sr"] is None:
                    row.append("n/a")
                else:
                    row.append(f"{100 * o['sr']:.0f} ({o['n_success']}/{o['n_trials']})")
            rows.append(row)
        out.append(f"<h3>{_e(cond)} conditions</h3>")
        out.append(_table(["part", *methods], rows, id=f"per-part-{cond}"))
    return "\n".join(out)


def _figure_list(figures) -> list[tuple[str, str]]:
    """``figures`` as ``(path, caption)`` pairs."""
    if isinstance(figures, Mapping):
        return [(str(p), str(c)) for p, c in figures.items()]
    pairs = []
    for f in figures:
        if isinstance(f, str | os.PathLike):
            pairs.append((os.fspath(f), os.path.basename(os.fspath(f))))
        elif isinstance(f, Sequence) and len(f) == 2:
            pairs.append((os.fspath(f[0]), str(f[1])))
        else:
            raise ValueError(f"figures must hold paths or (path, caption) pairs, got {f!r}")
    return pairs


def _figures(figures) -> str:
    pairs = _figure_list(figures)
    if not pairs:
        return '<h2>Figures</h2>\n<p class="note">No figures (run without --no-plots).</p>'
    out = ["<h2>Figures</h2>"]
    for path, caption in pairs:
        try:
            with open(path, "rb") as f:
                data = base64.b64encode(f.read()).decode("ascii")
        except OSError as err:
            raise ValueError(f"figures: cannot read {path!r} ({err})") from None
        name = os.path.basename(path)
        out.append(
            f'<figure id="{_e(name)}"><img src="data:image/png;base64,{data}" alt="{_e(name)}">'
            f"<figcaption><b>{_e(name)}</b>: {_e(caption)}</figcaption></figure>"
        )
    return "\n".join(out)


def render(summary: Mapping, figures=()) -> str:
    """The report of ``summary`` (:func:`jaxvs.evaluation.evaluate`'s, with the settings
    ``jaxvs evaluate`` adds) as an HTML string; ``figures`` as :func:`write_report` takes
    them. Every text from the summary or a caption is escaped."""
    if not isinstance(summary, Mapping) or "results" not in summary:
        raise ValueError(
            "summary must be an evaluation's summary (a mapping with 'results'), got "
            f"{type(summary).__name__}"
        )
    parts = ", ".join(map(str, summary.get("objects", [])))
    title = f"jaxvs evaluate: {parts}"
    body = [
        f"<h1>{_e(title)}</h1>",
        _config(summary),
        _table_one(summary),
        _per_part(summary),
        _figures(figures),
    ]
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{_e(title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def write_report(summary: Mapping, figures, out_dir: str) -> str:
    """Writes :data:`FILE` under ``out_dir`` and returns its path.

    Args:
      summary: the evaluation's summary (``summary.json``'s dict): its settings, Table I
        (``summary["results"][condition][method]``, :func:`jaxvs.evaluation.summarize_scores`)
        and per-part rates.
      figures: the PNGs to show, in order: paths (captioned by their file names), ``(path,
        caption)`` pairs, or a mapping path -> caption (e.g. from
        :func:`jaxvs.plots.captions`); empty for a report without figures. Each is embedded
        (see the module's docstring).
      out_dir: the folder, created if missing.

    Raises:
      ValueError: ``summary`` without results, or ``figures`` holding something other than
        paths and pairs, or a path that cannot be read (the message names the argument).
    """
    page = render(summary, figures)
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, FILE)
    with open(path, "w", encoding="utf-8") as f:
        f.write(page)
    return path
