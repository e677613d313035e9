"""The figures of ``jaxvs evaluate`` say what they show: a title naming the part and condition
(and the trial of an example episode), every axis labelled with its unit, a legend that explains
every line style and marker drawn, and no title printed over another.

The evaluation is a fake one of the shapes :func:`jaxvs.evaluation.evaluate` returns (no episode
is run: plotting is what is under test); the figures are read through ``plots``' ``inspect``
hook, which sees each :class:`matplotlib.figure.Figure` after it is saved.
"""

from __future__ import annotations

import re
import types

import numpy as np
import pytest

from jaxvs import plots, servo

PARTS = ["gear", "pipe"]
CONDITIONS = ["normal", "adverse"]
TRIALS = 2
METHODS = ("ibvs", "pbvs", "ekf")
STEPS = 40
DT = 1.0 / 30.0


def _look_down(x, y, z):
    """``T_co`` (4, 4) of a camera at ``(x, y, z)`` (m, object frame) looking straight down."""
    T_oc = np.eye(4)
    T_oc[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_oc[:3, 3] = (x, y, z)
    return np.linalg.inv(T_oc)


def fake_batch(first_part: int = 0):
    """What the figures read of a :class:`jaxvs.evaluation.Batch`, nested parts x conditions x
    trials as ``make_batch`` nests them; ``first_part`` the part of the first rows."""
    order = [first_part] + [i for i in range(len(PARTS)) if i != first_part]
    rows = [(o, c == "adverse", t) for o in order for c in CONDITIONS for t in range(TRIALS)]
    B = len(rows)
    rng = np.random.default_rng(0)
    start = [_look_down(*rng.uniform(-0.1, 0.1, 2), 0.3) for _ in range(B)]
    goal = [_look_down(*rng.uniform(-0.05, 0.05, 2), 0.15) for _ in range(B)]
    return types.SimpleNamespace(
        object_id=np.array([r[0] for r in rows], np.int32),
        adverse=np.array([r[1] for r in rows]),
        trial_id=np.array([(0, 0, r[2]) for r in rows], np.uint32),
        scenario=types.SimpleNamespace(T_co=np.stack(start), T_cdo=np.stack(goal)),
    )


def fake_episodes(batch, rows, rng) -> servo.Episode:
    """Episodes (leading axis ``len(rows)``) moving each row's camera from its start to its goal."""
    T0, T1 = batch.scenario.T_co[rows], batch.scenario.T_cdo[rows]
    s = np.linspace(0.0, 1.0, STEPS)[None, :, None, None]
    T_co = T0[:, None] * (1 - s) + T1[:, None] * s  # rotations are equal: still poses
    n = len(rows)
    return servo.Episode(
        T_co=T_co, v=0.01 * rng.standard_normal((n, STEPS, 6)),
        Sigma_v=np.broadcast_to(1e-4 * np.eye(6), (n, STEPS, 6, 6)), entropy=np.zeros((n, STEPS)),
        scale=np.ones((n, STEPS)), est_te=np.zeros((n, STEPS)), est_re=np.zeros((n, STEPS)),
        n_used=np.full((n, STEPS), 9), ok=np.ones((n, STEPS), bool),
        active=np.ones((n, STEPS), bool), T_co_final=T_co[:, -1], v_final=np.zeros((n, 6)),
        converged=np.ones(n, bool), steps_run=np.full(n, STEPS - 5), T_cdo=T1,
        teach_ok=np.ones(n, bool),
    )  # fmt: skip


def fake_scores(B, rng):
    """Per-trial uncertainty scores; IBVS predicts no uncertainty (all zeros), as it does."""
    return {
        m: dict(mean_unc=np.abs(rng.standard_normal(B)) * (m != "ibvs"),
                mean_err=np.abs(rng.standard_normal(B)), pearson_unc=rng.uniform(-1, 1, B))
        for m in METHODS
    }  # fmt: skip


def _title_boxes(fig):
    """(text, window extent) of the figure's title and every panel's, as drawn."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    boxes = (
        [(fig._suptitle.get_text(), fig._suptitle.get_window_extent(r))] if fig._suptitle else []
    )
    return boxes + [(ax.get_title(), ax.title.get_window_extent(r)) for ax in fig.axes]


def draw(tmp_path, first_part: int = 0, examples_per_method: int = 1):
    """``{file name: Figure}`` of :func:`jaxvs.plots.all_figures` on the fake evaluation, each
    figure with ``title_boxes`` (:func:`_title_boxes`, measured before the figure is closed)."""
    rng = np.random.default_rng(1)
    batch = fake_batch(first_part)
    rows = list(range(examples_per_method))
    examples = {m: fake_episodes(batch, rows, rng) for m in METHODS}
    figures = {}

    def inspect(fig, path):
        fig.title_boxes = _title_boxes(fig)
        figures[path.rsplit("/", 1)[-1]] = fig

    paths = plots.all_figures(
        examples, fake_scores(len(batch.adverse), rng), batch, DT, str(tmp_path), objects=PARTS,
        inspect=inspect,
    )  # fmt: skip
    assert [p.rsplit("/", 1)[-1] for p in paths] == list(plots.FILES) == list(figures)
    return figures


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    return draw(tmp_path_factory.mktemp("figures"))


def _axes_labels(ax) -> list[str]:
    labels = [ax.get_xlabel(), ax.get_ylabel()]
    if hasattr(ax, "get_zlabel"):
        labels.append(ax.get_zlabel())
    return labels


def _legend_entries(fig, ax):
    """(handle, label) of the legends that can explain ``ax``'s artists: its own and the
    figure's."""
    entries = []
    for leg in [ax.get_legend(), *fig.legends]:
        if leg is not None:
            texts = [t.get_text() for t in leg.get_texts()]
            entries += list(zip(leg.legend_handles, texts, strict=True))
    return entries


def _style(line):
    from matplotlib.colors import to_rgba

    ls = line.get_linestyle()
    marker = line.get_marker()
    return (
        "None" if ls in ("None", "none", "", " ") else ls,
        "None" if marker in (None, "None", "none", "", " ") else marker,
        to_rgba(line.get_color()),
    )


def unexplained(fig) -> list[str]:
    """The artists drawn on ``fig``'s axes that no legend entry explains: a line (or marker
    series) whose line style, marker and colour no legend handle has, a histogram whose label
    no legend shows, a scatter collection without a label in a legend."""
    from matplotlib.container import BarContainer
    from matplotlib.lines import Line2D

    missing = []
    for ax in fig.axes:
        entries = _legend_entries(fig, ax)
        styles = {_style(h) for h, _ in entries if isinstance(h, Line2D)}
        texts = {t for _, t in entries}
        for line in ax.get_lines():
            if _style(line) not in styles:
                missing.append(f"{ax.get_title()!r}: line {_style(line)} ({line.get_label()!r})")
        for c in ax.containers:  # a histogram's label is on its first bar
            label = c.patches[0].get_label() if c.patches else c.get_label()
            if isinstance(c, BarContainer) and label not in texts:
                missing.append(f"{ax.get_title()!r}: histogram {label!r}")
        for coll in ax.collections:
            if coll.get_label() not in texts:
                missing.append(f"{ax.get_title()!r}: collection {coll.get_label()!r}")
    return missing


def _suptitle(fig) -> str:
    return fig._suptitle.get_text() if fig._suptitle is not None else ""


@pytest.mark.slow
@pytest.mark.parametrize("name", plots.FILES)
def test_every_figure_has_a_title_naming_the_part_and_the_condition(figures, name):
    title = _suptitle(figures[name])
    assert "gear" in title, title
    assert "normal" in title, title
    for ax in figures[name].axes:
        assert ax.get_title(), f"{name}: a panel without a title"


@pytest.mark.parametrize("name", ["episode.png", "trajectories.png"])
def test_an_example_episode_figure_names_its_trial(figures, name):
    assert re.search(r"\btrial 0\b", _suptitle(figures[name])), _suptitle(figures[name])


def test_the_pooled_figure_names_every_part_and_condition_it_pools(figures):
    title = _suptitle(figures["uncertainty.png"])
    for word in [*PARTS, *CONDITIONS, f"{TRIALS} trials each"]:
        assert word in title, title


@pytest.mark.slow
def test_the_titles_follow_the_example_when_another_part_comes_first(tmp_path):
    figs = draw(tmp_path, first_part=1)
    assert "pipe, normal condition, trial 0" in _suptitle(figs["episode.png"])
    assert "gear" not in _suptitle(figs["episode.png"])


@pytest.mark.parametrize("name", plots.FILES)
def test_every_axis_is_labelled_with_its_unit(figures, name):
    for ax in figures[name].axes:
        for label in _axes_labels(ax):
            assert re.search(r"\([^()]+\)$", label), f"{name} {ax.get_title()!r}: {label!r}"


def test_the_units_are_the_quantities_own(figures):
    episode = figures["episode.png"].axes
    assert all(ax.get_xlabel() == "time (s)" for ax in episode)
    assert "TE (mm)" in episode[0].get_ylabel() and "RE (deg)" in episode[0].get_ylabel()
    for ax in figures["trajectories.png"].axes:
        assert _axes_labels(ax) == ["x (m)", "y (m)", "z (m)"]
    scatter, hist = figures["uncertainty.png"].axes
    assert "m/s" in scatter.get_xlabel() and "m/s" in scatter.get_ylabel()
    assert hist.get_ylabel() == "episodes (count)"


@pytest.mark.parametrize("name", plots.FILES)
def test_every_line_style_and_marker_is_in_a_legend(figures, name):
    assert not unexplained(figures[name])


def test_the_trajectory_legend_names_the_dashed_line_the_star_and_the_square(figures):
    fig = figures["trajectories.png"]
    (legend,) = fig.legends
    by_style = {_style(h)[:2]: t.get_text() for h, t in zip(legend.legend_handles,
                                                          legend.get_texts(), strict=True)}  # fmt: skip
    assert "straight line" in by_style[("--", "None")]
    assert "desired" in by_style[("None", "*")]
    assert "object origin" in by_style[("None", "s")]


def test_several_episodes_are_told_apart_in_the_legend(tmp_path):
    fig = draw(tmp_path, examples_per_method=2)["trajectories.png"]
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert sum("trial 0" in t for t in texts) == 1 and sum("trial 1" in t for t in texts) == 1
    assert "gear" in _suptitle(fig) and "normal" in _suptitle(fig)


def test_the_uncertainty_figure_leaves_out_a_method_without_uncertainty(figures):
    texts = [t for ax in figures["uncertainty.png"].axes for _, t in
             _legend_entries(figures["uncertainty.png"], ax)]  # fmt: skip
    assert texts and not any(t.startswith("ibvs") for t in texts)
    assert any(t.startswith("ekf, adverse") for t in texts)  # the marker tells the condition


@pytest.mark.parametrize("name", plots.FILES)
def test_no_title_prints_over_another(figures, name):
    boxes = figures[name].title_boxes
    assert len(boxes) == 1 + len(figures[name].axes)
    for i, (a, box_a) in enumerate(boxes):
        for b, box_b in boxes[i + 1 :]:
            assert not box_a.overlaps(box_b), f"{name}: {a!r} over {b!r}"


def test_the_figures_are_written_and_old_calls_still_work(tmp_path):
    rng = np.random.default_rng(2)
    batch = fake_batch()
    examples = {m: fake_episodes(batch, [0], rng) for m in METHODS}
    paths = plots.all_figures(examples, fake_scores(8, rng), batch, DT, str(tmp_path))
    assert all((tmp_path / p.rsplit("/", 1)[-1]).stat().st_size > 1000 for p in paths)
    path = plots.episode_errors(examples, batch.scenario.T_cdo[0], DT, str(tmp_path / "e.png"))
    assert (tmp_path / "e.png").stat().st_size > 1000 and path.endswith("e.png")


def test_the_example_label_names_each_rows_part_condition_and_trial():
    batch = fake_batch()
    labels = [plots.example_label(batch, PARTS, i) for i in range(len(batch.adverse))]
    assert labels == [f"{p}, {c} condition, trial {t}"
                      for p in PARTS for c in CONDITIONS for t in range(TRIALS)]  # fmt: skip


def test_a_part_name_missing_from_objects_is_an_error_naming_the_argument(tmp_path):
    with pytest.raises(ValueError, match="objects"):
        plots.example_label(fake_batch(first_part=1), objects=["gear"])
