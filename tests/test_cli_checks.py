"""``jaxvs demo`` and ``jaxvs evaluate`` refuse bad options with ``error: ...`` and exit code 2.

Each command is given a tiny run (a few steps, one trial), so a check that is missing shows as a
run that finishes (or a traceback) rather than as a long wait.
"""

from __future__ import annotations

import pytest

from jaxvs import cli, detector


def _evaluate(tmp_path, *argv):
    small = ["--objects", "gear", "--methods", "ekf", "--conditions", "normal", "--trials", "1",
             "--steps", "2", "--world", "free", "--out", str(tmp_path), "--no-plots", "--quiet"]  # fmt: skip
    return cli.main(["evaluate", *small, *argv])


@pytest.mark.parametrize("gain", ["0", "-1", "nan", "inf"])
def test_demo_refuses_a_gain_that_is_not_a_finite_positive_number(gain, capsys):
    assert cli.main(["demo", "--steps", "2", "--gain", gain]) == 2
    assert capsys.readouterr().err.startswith("error: --gain must be a finite number > 0")


@pytest.mark.parametrize("steps", ["0", "-1"])
def test_demo_refuses_steps_below_one(steps, capsys):
    assert cli.main(["demo", "--steps", steps]) == 2
    assert capsys.readouterr().err.startswith(f"error: --steps must be an int >= 1, got {steps}")


@pytest.mark.parametrize("gain", ["0", "-1", "nan", "inf"])
def test_evaluate_refuses_a_gain_that_is_not_a_finite_positive_number(gain, tmp_path, capsys):
    assert _evaluate(tmp_path, "--gain", gain) == 2
    assert capsys.readouterr().err.startswith("error: --gain must be a finite number > 0")


@pytest.mark.parametrize("workers", ["1", "4"])
def test_evaluate_refuses_render_workers_without_the_network_detector(workers, tmp_path, capsys):
    assert _evaluate(tmp_path, "--render-workers", workers) == 2
    assert "error: --render-workers applies to --detector network only" in capsys.readouterr().err


@pytest.mark.parametrize("covariance", detector.COVARIANCES)  # every value the flag must accept
def test_evaluate_refuses_a_covariance_without_the_network_detector(covariance, tmp_path, capsys):
    assert _evaluate(tmp_path, "--covariance", covariance) == 2
    assert "error: --covariance applies to --detector network only" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--noise-px", "0"),
        ("--noise-px", "-1"),
        ("--outlier-rate", "1.5"),
        ("--dropout-rate", "-0.1"),
    ],
)
def test_demo_refuses_bad_keypoint_noise_naming_the_flag(flag, value, capsys):
    assert cli.main(["demo", "--steps", "2", flag, value]) == 2
    assert capsys.readouterr().err.startswith(f"error: {flag} must be")


@pytest.mark.parametrize(
    "flag, value, message",
    [
        ("--te-max", "-1", "--te-max must be a finite number > 0 (m)"),
        ("--te-max", "0", "--te-max must be a finite number > 0 (m)"),
        ("--te-max", "nan", "--te-max must be a finite number > 0 (m)"),
        ("--te-max", "inf", "--te-max must be a finite number > 0 (m)"),
        ("--re-max", "0", "--re-max must be in (0, 180] (degrees)"),
        ("--re-max", "-5", "--re-max must be in (0, 180] (degrees)"),
        ("--re-max", "181", "--re-max must be in (0, 180] (degrees)"),
        ("--re-max", "nan", "--re-max must be in (0, 180] (degrees)"),
    ],
)
def test_evaluate_refuses_bad_camera_thresholds_naming_the_flag(
    flag, value, message, tmp_path, capsys
):
    assert _evaluate(tmp_path, flag, value) == 2
    assert capsys.readouterr().err.startswith(f"error: {message}, got ")


class _Stop(Exception):
    pass


@pytest.mark.parametrize(
    "argv, te_max, re_max_deg",
    [([], 0.010, 5.0), (["--te-max", "0.002", "--re-max", "180"], 0.002, 180.0)],
)
def test_evaluate_passes_the_camera_thresholds_on(argv, te_max, re_max_deg, tmp_path, monkeypatch):
    from jaxvs import evaluation

    seen = {}

    def fake(*args, **kwargs):
        seen.update(kwargs)
        raise _Stop

    monkeypatch.setattr(evaluation, "evaluate", fake)
    with pytest.raises(_Stop):
        _evaluate(tmp_path, *argv)
    assert (seen["te_max"], seen["re_max_deg"]) == (te_max, re_max_deg)
