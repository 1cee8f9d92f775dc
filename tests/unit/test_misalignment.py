"""Misalignment mapping: basis, derivatives, least-squares fit, presets, reference curves."""

from __future__ import annotations

import json
import math
from importlib import resources

import numpy as np
import pytest

from exotune.core.misalignment import (
    BASIS_TERMS,
    IDENTITY,
    PAPER_TABLE_II,
    MisalignmentError,
    MisalignmentWeights,
    apply_misalignment,
    basis,
    derivatives,
    fit_misalignment,
    reference_cycle,
    time_normalize,
)
from exotune.core.reference import available_curves, curve_source, load_curve

W_TRUE = PAPER_TABLE_II.vector


def gait_like_cycles(
    n_cycles: int = 12, *, seed: int = 0, n_samples: int = 101
) -> tuple[list[np.ndarray], list[float]]:
    """Smooth cycles with two harmonics of random amplitude and phase, random durations."""
    rng = np.random.default_rng(seed)
    phase = np.linspace(0.0, 1.0, n_samples)
    cycles, durations = [], []
    for _ in range(n_cycles):
        x = (
            20.0
            + rng.uniform(10.0, 30.0) * np.sin(2 * np.pi * phase + rng.uniform(0, 2 * np.pi))
            + rng.uniform(2.0, 8.0) * np.sin(4 * np.pi * phase + rng.uniform(0, 2 * np.pi))
        )
        cycles.append(x)
        durations.append(float(rng.uniform(0.9, 1.5)))
    return cycles, durations


def mapped_exactly(cycles: list[np.ndarray], durations: list[float]) -> list[np.ndarray]:
    """t = φ(x)·w_true with the same derivatives the fit uses."""
    out = []
    for x, duration_s in zip(cycles, durations, strict=True):
        xdot, xddot = derivatives(x, (x.size - 1) / duration_s)
        out.append(basis(x, xdot, xddot) @ W_TRUE)
    return out


# --- basis, derivatives, apply ---------------------------------------------------------------


def test_basis_terms_by_hand() -> None:
    phi = basis([2.0, -1.0], [10.0, 4.0], [3.0, 0.5])
    assert BASIS_TERMS == ("1", "x", "xdot", "xddot", "x*xdot", "x*xddot", "xdot*xddot")
    np.testing.assert_array_equal(
        phi,
        [
            [1.0, 2.0, 10.0, 3.0, 20.0, 6.0, 30.0],
            [1.0, -1.0, 4.0, 0.5, -4.0, -0.5, 2.0],
        ],
    )


def test_table_ii_preset_by_hand() -> None:
    # x = 70 deg, ẋ = 100 deg/s, ẍ = -2000 deg/s² and x = 30, ẋ = -50, ẍ = 400.
    phi = basis([70.0, 30.0], [100.0, -50.0], [-2000.0, 400.0])
    by_hand = [
        5.7
        + 0.67 * 70.0
        + 0.033 * 100.0
        + 3.1e-4 * -2000.0
        - 4.6e-4 * 70.0 * 100.0
        + 5.7e-6 * 70.0 * -2000.0
        - 2.5e-6 * 100.0 * -2000.0,
        5.7
        + 0.67 * 30.0
        + 0.033 * -50.0
        + 3.1e-4 * 400.0
        - 4.6e-4 * 30.0 * -50.0
        + 5.7e-6 * 30.0 * 400.0
        - 2.5e-6 * -50.0 * 400.0,
    ]
    np.testing.assert_allclose(phi @ PAPER_TABLE_II.vector, by_hand, rtol=1e-12)
    # 5.7 + 46.9 + 3.3 - 0.62 - 3.22 - 0.798 + 0.5 = 51.762
    assert by_hand[0] == pytest.approx(51.762)


def test_derivatives_are_exact_for_quadratics() -> None:
    rate_hz = 50.0
    time_s = np.arange(40) / rate_hz
    x = 3.0 + 20.0 * time_s - 15.0 * time_s**2
    xdot, xddot = derivatives(x, rate_hz)
    np.testing.assert_allclose(xdot, 20.0 - 30.0 * time_s, atol=1e-9)
    np.testing.assert_allclose(xddot, -30.0, atol=1e-7)


def test_apply_on_a_ramp_matches_the_analytic_mapping() -> None:
    rate_hz = 100.0
    slope_deg_s = 40.0
    x = 10.0 + slope_deg_s * np.arange(200) / rate_hz  # ẋ = 40 deg/s, ẍ = 0
    w0, w1, w2, _, w4, _, _ = PAPER_TABLE_II.w
    expected = w0 + w1 * x + w2 * slope_deg_s + w4 * x * slope_deg_s
    np.testing.assert_allclose(apply_misalignment(x, rate_hz, PAPER_TABLE_II), expected, rtol=1e-10)


def test_apply_on_a_parabola_uses_all_terms() -> None:
    rate_hz = 200.0
    time_s = np.arange(300) / rate_hz
    x = 5.0 + 60.0 * time_s - 25.0 * time_s**2
    v, a = 60.0 - 50.0 * time_s, -50.0
    w = PAPER_TABLE_II.w
    expected = w[0] + w[1] * x + w[2] * v + w[3] * a + w[4] * x * v + w[5] * x * a + w[6] * v * a
    np.testing.assert_allclose(apply_misalignment(x, rate_hz, PAPER_TABLE_II), expected, rtol=1e-9)


def test_identity_mapping_returns_the_signal() -> None:
    x = np.sin(np.linspace(0, 6, 100)) * 30.0
    np.testing.assert_allclose(apply_misalignment(x, 100.0, IDENTITY), x)


@pytest.mark.parametrize(
    ("x", "rate_hz", "match"),
    [
        ([1.0, 2.0], 100.0, "at least 3"),
        ([1.0, math.nan, 3.0], 100.0, "NaN"),
        ([1.0, 2.0, 3.0], 0.0, "positive"),
        (np.ones((3, 3)), 100.0, "1-D"),
    ],
)
def test_derivative_input_errors(x: object, rate_hz: float, match: str) -> None:
    with pytest.raises(MisalignmentError, match=match):
        derivatives(x, rate_hz)


def test_basis_refuses_mismatched_lengths() -> None:
    with pytest.raises(MisalignmentError, match="same length"):
        basis([1.0, 2.0], [1.0], [1.0, 2.0])


def test_time_normalize_keeps_ends() -> None:
    out = time_normalize(np.array([0.0, 10.0, 20.0]), 5)
    np.testing.assert_allclose(out, [0.0, 5.0, 10.0, 15.0, 20.0])


# --- weights ---------------------------------------------------------------------------------


def test_weights_json_round_trip() -> None:
    text = json.dumps(PAPER_TABLE_II.to_dict())
    assert MisalignmentWeights.from_dict(json.loads(text)) == PAPER_TABLE_II
    assert PAPER_TABLE_II.w == (5.7, 0.67, 0.033, 3.1e-4, -4.6e-4, 5.7e-6, -2.5e-6)


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ({"w": [1, 2, 3, 4, 5, 6]}, "7 numbers"),
        ({"w": [1, 2, 3, 4, 5, 6, 7, 8]}, "7 numbers"),
        ({"w": [1, 2, 3, 4, 5, 6, None]}, "w6 must be a number"),
        ({"w": [1, 2, 3, True, 5, 6, 7]}, "w3 must be a number"),
        ({"w": [1, 2, 3, 4, 5, 6, math.nan]}, "finite"),
        ({"w": "1234567"}, "list"),
        ({"source": "x"}, "lack 'w'"),
        ({"w": [0] * 7, "source": 3}, "'source' must be a string"),
        ({"w": [0] * 7, "scale": 1}, "unknown"),
    ],
)
def test_weights_validation(doc: dict[str, object], match: str) -> None:
    with pytest.raises(MisalignmentError, match=match):
        MisalignmentWeights.from_dict(doc)


# --- fit_misalignment -----------------------------------------------------------------------------


def test_fit_recovers_known_weights_exactly() -> None:
    cycles, durations = gait_like_cycles()
    targets = mapped_exactly(cycles, durations)
    fit = fit_misalignment(cycles, targets, cycle_durations_s=durations, source="synthetic")
    np.testing.assert_allclose(fit.weights.vector, W_TRUE, rtol=1e-8)
    assert fit.weights.source == "synthetic"
    assert fit.rank == 7
    assert fit.rmse_after_deg < 1e-9
    assert (fit.n_cycles, fit.n_points) == (12, 101)


def test_fit_with_a_common_sample_rate() -> None:
    cycles, _ = gait_like_cycles(6, seed=1, n_samples=101)
    durations = [1.0] * 6  # 101 samples at 100 Hz
    targets = mapped_exactly(cycles, durations)
    fit = fit_misalignment(cycles, targets, sample_rate_hz=100.0)
    np.testing.assert_allclose(fit.weights.vector, W_TRUE, rtol=1e-8)


def test_fit_with_noise_recovers_weights_approximately() -> None:
    cycles, durations = gait_like_cycles(seed=3)
    rng = np.random.default_rng(30)
    targets = [t + rng.normal(0.0, 0.1, t.size) for t in mapped_exactly(cycles, durations)]
    fit = fit_misalignment(cycles, targets, cycle_durations_s=durations)
    np.testing.assert_allclose(fit.weights.vector, W_TRUE, rtol=0.2)
    np.testing.assert_allclose(fit.weights.w[:2], W_TRUE[:2], rtol=0.01)
    assert fit.rmse_after_deg == pytest.approx(0.1, rel=0.2)


def test_fit_reduces_a_known_distortion() -> None:
    reference = reference_cycle("stair_ascent")
    rng = np.random.default_rng(5)
    cycles, durations = [], []
    for _ in range(10):
        n = int(rng.integers(90, 140))
        t = time_normalize(reference, n)
        # Misaligned encoder: gain 1.25, offset +6 deg, plus a little per-cycle wobble.
        cycles.append(1.25 * t + 6.0 + rng.normal(0.0, 0.5) + rng.normal(0.0, 0.3, n))
        durations.append(float(rng.uniform(1.0, 1.5)))
    fit = fit_misalignment(cycles, reference, cycle_durations_s=durations)
    assert fit.rmse_after_deg <= fit.rmse_before_deg
    assert fit.rmse_reduction_deg > 5.0
    assert fit.mean_mhf_reference_deg == pytest.approx(float(reference.max()))
    assert abs(fit.mean_mhf_after_deg - fit.mean_mhf_reference_deg) < abs(
        fit.mean_mhf_before_deg - fit.mean_mhf_reference_deg
    )
    assert fit.std_after_deg < fit.std_before_deg
    assert fit.std_reference_deg == pytest.approx(0.0, abs=1e-9)
    assert fit.mapped_cycles_deg.shape == fit.reference_cycles_deg.shape == (10, 101)
    doc = json.loads(json.dumps(fit.to_dict(), allow_nan=False))
    for key in (
        "rmse_before_deg",
        "rmse_after_deg",
        "mean_mhf_before_deg",
        "mean_mhf_after_deg",
        "mean_mhf_reference_deg",
        "std_before_deg",
        "std_after_deg",
        "std_reference_deg",
    ):
        assert isinstance(doc[key], float)
    assert MisalignmentWeights.from_dict(doc["weights"]) == fit.weights


def test_single_cycle_has_no_across_cycle_std() -> None:
    cycles, durations = gait_like_cycles(1)
    fit = fit_misalignment(cycles, mapped_exactly(cycles, durations), cycle_durations_s=durations)
    assert math.isnan(fit.std_before_deg)
    assert fit.to_dict()["std_before_deg"] is None


def test_fit_input_errors() -> None:
    cycles, durations = gait_like_cycles(3)
    targets = mapped_exactly(cycles, durations)
    with pytest.raises(MisalignmentError, match="no cycles"):
        fit_misalignment([], [], sample_rate_hz=100.0)
    with pytest.raises(MisalignmentError, match="3 measured cycles but 2 reference"):
        fit_misalignment(cycles, targets[:2], cycle_durations_s=durations)
    with pytest.raises(MisalignmentError, match="3 cycles but 1 cycle durations"):
        fit_misalignment(cycles, targets, cycle_durations_s=durations[:1])
    with pytest.raises(MisalignmentError, match="exactly one of"):
        fit_misalignment(cycles, targets)
    with pytest.raises(MisalignmentError, match="exactly one of"):
        fit_misalignment(cycles, targets, sample_rate_hz=100.0, cycle_durations_s=durations)
    with pytest.raises(MisalignmentError, match="cycle 1: duration must be positive"):
        fit_misalignment(cycles, targets, cycle_durations_s=[1.0, -1.0, 1.0])
    bad = [c.copy() for c in cycles]
    bad[2][5] = math.nan
    with pytest.raises(MisalignmentError, match="cycle 2: .*NaN"):
        fit_misalignment(bad, targets, cycle_durations_s=durations)
    bad_t = [t.copy() for t in targets]
    bad_t[0][0] = math.inf
    with pytest.raises(MisalignmentError, match="reference cycle 0: .*NaN or infinite"):
        fit_misalignment(cycles, bad_t, cycle_durations_s=durations)
    with pytest.raises(MisalignmentError, match="at least 3 samples"):
        fit_misalignment([np.array([1.0, 2.0])], [np.array([1.0, 2.0])], sample_rate_hz=100.0)
    with pytest.raises(MisalignmentError, match="n_points"):
        fit_misalignment(cycles, targets, cycle_durations_s=durations, n_points=2)
    with pytest.raises(MisalignmentError, match="too few"):
        fit_misalignment(cycles[:1], targets[:1], cycle_durations_s=durations[:1], n_points=5)


RAMP = np.linspace(0.0, 50.0, 101)


@pytest.mark.parametrize(
    ("cycles", "rank"),
    [
        ([np.full(101, 30.0), np.full(101, 31.0), np.full(101, 35.0)], 2),
        ([RAMP, RAMP + 1.0, RAMP + 2.0], 2),
        # Ramps of different slopes excite 1, x, ẋ and x·ẋ, but ẍ is rounding noise only.
        ([RAMP, 1.5 * RAMP + 1.0, 0.7 * RAMP - 2.0], 4),
    ],
    ids=["constant", "parallel-ramps", "ramps"],
)
def test_rank_deficient_design_is_reported(cycles: list[np.ndarray], rank: int) -> None:
    with pytest.raises(MisalignmentError, match=rf"rank {rank} < 7"):
        fit_misalignment(cycles, reference_cycle(), sample_rate_hz=100.0)


# --- reference curves ------------------------------------------------------------------------


def test_reference_curves_ship_with_the_package() -> None:
    data = resources.files("exotune.core").joinpath("data")
    assert data.joinpath("README.md").is_file()
    names = available_curves()
    assert set(names) == {
        "bovi2011_thigh",
        "bovi2011_vertical_grf",
        "reznick2021_stair_thigh",
        "reznick2021_sit_stand_hip",
    }
    for name in names:
        assert data.joinpath(f"{name}.csv").read_text(encoding="utf-8").startswith("# source:")
        assert "20" in curve_source(name)  # a year in the citation
        columns = load_curve(name)
        assert len(columns) >= 2
        lengths = {v.size for v in columns.values()}
        assert lengths in ({101}, {150}), name
        for column, values in columns.items():
            assert np.all(np.isfinite(values)), (name, column)
            assert not values.flags.writeable


def test_curve_columns() -> None:
    thigh = load_curve("bovi2011_thigh")
    assert list(thigh)[0] == "pct_gait_cycle"
    for task in ("walk", "stair_ascent", "stair_descent"):
        assert f"{task}_mean_deg" in thigh
        assert f"{task}_sd_deg" in thigh
    assert "stair_ascent_mean_bw" in load_curve("bovi2011_vertical_grf")
    assert "thigh_i35_deg" in load_curve("reznick2021_stair_thigh")
    assert "stand2sit_hip_mean_deg" in load_curve("reznick2021_sit_stand_hip")
    with pytest.raises(KeyError, match="unknown reference curve"):
        load_curve("nope")


def test_reference_cycles() -> None:
    ascent = reference_cycle()
    assert ascent.shape == (101,)
    assert ascent.max() == pytest.approx(60.154)  # Bovi young, close to the paper's 60.55
    assert reference_cycle("walk").max() == pytest.approx(27.194)
    assert reference_cycle("stair_descent").shape == (101,)
    reznick = reference_cycle("stair_ascent", "reznick2021", incline_deg=20)
    assert reznick.shape == (151,)
    assert reznick[0] == reznick[-1] == pytest.approx(39.783)  # closed at MHF
    with pytest.raises(ValueError, match="stair curves only"):
        reference_cycle("walk", "reznick2021")
    with pytest.raises(ValueError, match="incline_deg"):
        reference_cycle("stair_descent", "reznick2021", incline_deg=40)
    with pytest.raises(ValueError, match="unknown task"):
        reference_cycle("sit")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown reference source"):
        reference_cycle("walk", "winter")  # type: ignore[arg-type]
