"""The paper's simulation policies: baselines B0-B2, TURBO, factors D1-D3, the heatmap."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from helpers import ReferenceTables

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Settings, compile_rows, rtt_grid
from curves.plot import plot_heatmap, plot_policies, set_title_with_provenance
from curves.simulate import (
    Service,
    SimulationRow,
    baseline_policies,
    bundle_compressed,
    bundle_services,
    factor_policies,
    gain_over_b0,
    heatmap,
    is_compressed,
    rtt_mapping,
    simulate,
    single_cloud_config,
)
from curves.utility import AffineWeight, Candidate, service_curve

RTT = 0.020


def cand(config: str, size_mb: float, t_exec_ms: float, accuracy: float) -> Candidate:
    """A candidate in the authors' units (megabits, ms) with the identity f_s."""
    return Candidate(config, size_mb * 1e6, t_exec_ms, accuracy, accuracy, size_mb == 0)


# Sizes and runtimes from shared/reference/turbo-authors-experiment-model-info.csv; accuracies
# are COCO val2017 stand-ins (minus a little for lossy JPEG), not the paper's Waymo numbers.
DETECTION = (
    cand("ed1-vehicle", 0.0, 135.6, 0.401),
    cand("ed2-image-raw", 58.98, 35.1, 0.434),
    cand("ed2-input-raw", 14.16, 43.2, 0.434),
    cand("ed2-input-jpeg90", 0.95, 51.3, 0.429),
    cand("ed4-image-raw", 58.98, 45.1, 0.492),
    cand("ed4-image-png", 33.82, 284.0, 0.492),
    cand("ed4-input-raw", 25.17, 55.0, 0.492),
    cand("ed4-input-jpeg90", 1.63, 70.5, 0.487),
)
MOTION = (cand("motioncnn-vehicle", 0.0, 241.77, 0.2213), cand("mtr-cloud", 0.1462, 45.86, 0.3995))
SERVICES = (
    Service("front", 150.0, DETECTION),
    Service("side_left", 150.0, DETECTION),
    Service("motion", 250.0, MOTION),
)
B0_ACCURACY = (0.401 + 0.401 + 0.2213) / 3
BANDWIDTHS = np.arange(0.0, 3000e6, 5e6)


def by_policy(rows: tuple[SimulationRow, ...]) -> dict[str, np.ndarray]:
    curves: dict[str, list[float]] = {}
    for row in rows:
        curves.setdefault(row.policy, []).append(row.mean_accuracy)
    return {policy: np.array(accuracy) for policy, accuracy in curves.items()}


def b_c(size_mb: float, t_exec_ms: float, t_slo_ms: float) -> float:
    """S / slack, rounded up to a whole bit/s as the curves store it."""
    return math.ceil(size_mb * 1e6 / ((t_slo_ms - t_exec_ms) / 1e3 - RTT))


def test_turbo_dominates_the_baselines() -> None:
    accuracy = by_policy(simulate(SERVICES, baseline_policies(), BANDWIDTHS, [RTT]))
    assert set(accuracy) == {"B0", "B1", "B2", "TURBO"}
    np.testing.assert_allclose(accuracy["B0"], B0_ACCURACY)  # flat
    for policy in ("B0", "B1", "B2"):
        assert (accuracy["TURBO"] >= accuracy[policy] - 1e-12).all()
        assert accuracy[policy][0] == pytest.approx(B0_ACCURACY)  # no bandwidth: on-vehicle
    assert accuracy["TURBO"][0] == pytest.approx(B0_ACCURACY)
    assert accuracy["TURBO"].max() > accuracy["B2"].max()


def test_equal_split_baselines_step_where_every_share_fits() -> None:
    # B1: ED4 on the raw image needs 694.7 Mbps per camera, i.e. 3 x 694.7 Mbps in total.
    image_raw = b_c(58.98, 45.1, 150)
    assert image_raw == pytest.approx(694.6996e6, rel=1e-6)
    mtr = b_c(0.1462, 45.86, 250)
    policies = baseline_policies()
    low, high, motion_only = 3 * image_raw * 0.999, 3 * image_raw, 3 * mtr
    rows = simulate(SERVICES, policies[1:2], [motion_only, low, high], [RTT])
    on_cloud = (0.492 + 0.492 + 0.3995) / 3
    assert [r.mean_accuracy for r in rows] == pytest.approx(
        [(0.401 + 0.401 + 0.3995) / 3, (0.401 + 0.401 + 0.3995) / 3, on_cloud]
    )
    # B2: ED4 with JPEG q90 input needs only 27.4 Mbps per camera.
    jpeg = b_c(1.63, 70.5, 150)
    [row] = simulate(SERVICES, policies[2:3], [3 * jpeg], [RTT])
    assert row.mean_accuracy == pytest.approx((0.487 + 0.487 + 0.3995) / 3)


def test_b1_config_can_be_set_per_service() -> None:
    policy = baseline_policies(b1_config={"front": "ed2-image-raw", "side_left": "ed4-image-raw"})[
        1
    ]
    [row] = simulate(SERVICES, [policy], [3e9], [RTT])
    assert row.mean_accuracy == pytest.approx((0.434 + 0.492 + 0.3995) / 3)


def test_factor_analysis_adds_up() -> None:
    accuracy = by_policy(simulate(SERVICES, factor_policies(), BANDWIDTHS, [RTT]))
    assert (accuracy["D2"] >= accuracy["D1"] - 1e-12).all()
    assert (accuracy["D3"] >= accuracy["D2"] - 1e-12).all()
    assert (accuracy["D3"] > accuracy["D2"] + 0.01).any()  # compression buys something
    # D1's first camera step: ED2 on the raw preprocessed input at a 163 Mbps share each.
    first = b_c(14.16, 43.2, 150)
    [below, at] = simulate(SERVICES, factor_policies()[:1], [3 * first * 0.999, 3 * first], [RTT])
    assert at.mean_accuracy - below.mean_accuracy == pytest.approx(2 * (0.434 - 0.401) / 3)


def test_heatmap_gain() -> None:
    rtts = [0.0, RTT, 0.1, 0.3]
    bandwidths, grid_rtts, gain = gain_over_b0(heatmap(SERVICES, [0.0, 150e6, 1e9], rtts))
    assert bandwidths.tolist() == [0.0, 150e6, 1e9]
    assert grid_rtts.tolist() == rtts
    assert gain.shape == (4, 3)
    assert (gain >= -1e-9).all()
    assert gain[:, 0] == pytest.approx(0.0)  # no bandwidth, no gain
    assert gain[-1] == pytest.approx(0.0)  # 300 ms RTT: past every SLO
    assert gain[1, 1] > 5.0  # accuracy points at 150 Mbps and 20 ms


def test_gain_needs_both_policies_on_the_grid() -> None:
    rows = simulate(SERVICES, baseline_policies()[:1], [0.0], [RTT])
    with pytest.raises(ValueError, match="grid point"):
        gain_over_b0(rows)


def test_row_to_dict() -> None:
    row = SimulationRow("TURBO", 150e6, 0.02, 0.5)
    assert row.to_dict() == {
        "policy": "TURBO",
        "bandwidth_mbps": 150.0,
        "rtt_ms": 20.0,
        "mean_accuracy": 0.5,
    }


def test_single_cloud_config() -> None:
    assert single_cloud_config(SERVICES[0], "ed4-image-raw") == "ed4-image-raw"
    assert single_cloud_config(SERVICES[2], "ed4-image-raw") == "mtr-cloud"
    with pytest.raises(ValueError, match="front"):
        single_cloud_config(SERVICES[0], "ed6-image-raw")


def test_the_only_cloud_configuration_stands_in_only_for_another_model() -> None:
    """Found in review: a camera offering only ed4-input-jpeg90 silently got it for B1's
    ed4-image-raw. Only a service without the model (motion) falls back."""
    rear = Service("rear", 150.0, (DETECTION[0], DETECTION[7]))
    with pytest.raises(ValueError, match="rear offers no cloud configuration 'ed4-image-raw'"):
        single_cloud_config(rear, "ed4-image-raw")
    assert single_cloud_config(rear, "ed2-image-raw") == "ed4-input-jpeg90"  # no ED2 there
    assert single_cloud_config(rear, {"front": "ed4-image-raw"}) == "ed4-input-jpeg90"
    # The models can be given (a bundle's rows), not read off the configuration ids.
    named = Service("rear", 150.0, (DETECTION[0], DETECTION[7]), ("ed1", "ed2"))
    with pytest.raises(ValueError, match="runs model ed2"):
        single_cloud_config(named, "ed2-image-raw")
    assert single_cloud_config(named, "ed4-image-raw") == "ed4-input-jpeg90"
    with pytest.raises(ValueError, match="one model per candidate"):
        Service("rear", 150.0, (DETECTION[0],), ("ed1", "ed2"))


def test_is_compressed() -> None:
    assert is_compressed("ed4-input-jpeg90")
    assert is_compressed("ed4-image-png")
    assert not is_compressed("ed4-image-raw")
    assert not is_compressed("mtr-cloud")


def test_plots_are_written_atomically(tmp_path: Path) -> None:
    rows = simulate(SERVICES, baseline_policies(), BANDWIDTHS[::20], [RTT])
    plot_policies(rows, tmp_path / "policies.png")
    plot_heatmap(heatmap(SERVICES, [0.0, 150e6, 1e9], [0.0, RTT]), tmp_path / "heat.png")
    for name in ("policies.png", "heat.png"):
        assert (tmp_path / name).read_bytes().startswith(b"\x89PNG")
    with pytest.raises(ValueError):
        plot_heatmap(rows[:1], tmp_path / "broken.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["heat.png", "policies.png"]
    # formats.atomic.atomic_output: the folder is made, no temporary file is left behind
    plot_policies(rows, tmp_path / "new" / "deeper" / "p.svg")
    assert [p.name for p in (tmp_path / "new" / "deeper").iterdir()] == ["p.svg"]


def test_subtitles_share_one_layout() -> None:
    from matplotlib.figure import Figure

    axes = Figure().add_subplot()
    set_title_with_provenance(axes, "T", "x " * 80, ["a note"])
    [text] = axes.texts
    assert text.get_text().splitlines()[-1] == "a note" and len(text.get_text().splitlines()) == 3
    assert axes.title.get_text() == "T"
    bare = Figure().add_subplot()
    set_title_with_provenance(bare, "T", None)
    assert len(bare.texts) == 0 and bare.title.get_text() == "T"


# --- from a bundle ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory, reference_tables: ReferenceTables) -> Bundle:
    rows, accuracy = reference_tables
    settings = Settings(rtt_ms=rtt_grid(0, 100, 20), weights={"motion": AffineWeight(2.0, 0.1)})
    path = tmp_path_factory.mktemp("sim") / "ref.curves.zip"
    write_bundle(path, compile_rows(rows, accuracy, settings), [])
    return Bundle.load(path)


def test_bundle_services_give_the_bundles_curves(bundle: Bundle) -> None:
    services = bundle_services(bundle)
    assert [s.name for s in services] == list(bundle.services)
    assert [s.t_slo_ms for s in services] == [150.0] * 5 + [250.0]
    for rtt_ms in bundle.rtt_grid_ms:
        got = [
            service_curve(s.name, s.candidates, rtt_ms, s.t_slo_ms, s.late_utility)
            for s in services
        ]
        assert tuple(got) == bundle.curves(rtt_ms)


def test_turbo_is_the_bundles_allocation(bundle: Bundle) -> None:
    # With f_s not the identity for motion, TURBO maximises utility, and reports its accuracy.
    bandwidths = [0.0, 30.0, 150.0, 700.0]
    rows = simulate(
        bundle_services(bundle), baseline_policies()[3:], [b * 1e6 for b in bandwidths], [0.04]
    )
    for row, bandwidth in zip(rows, bandwidths, strict=True):
        allocation = bundle.allocate(bandwidth, 40)
        accuracy = [c.accuracy for c in allocation.services]
        assert row.mean_accuracy == pytest.approx(float(np.mean(accuracy)), abs=1e-12)


@pytest.mark.parametrize("rtt_ms", [20.0, 30.0, 100.0, 101.0, 250.0])
def test_turbo_and_d3_do_what_the_vehicle_does(bundle: Bundle, rtt_ms: float) -> None:
    """On the grid, between grid points (the next one up) and above it (on-vehicle), TURBO
    and D3 are Bundle.allocate's allocations, with its note or fallback."""
    bandwidths = [0.0, 30.0, 150.0, 700.0, 3000.0]
    policies = (*baseline_policies()[3:], factor_policies(bundle_compressed(bundle))[2])
    rows = simulate(
        bundle_services(bundle),
        policies,
        [b * 1e6 for b in bandwidths],
        [rtt_ms / 1e3],
        bundle.rtt_grid_ms,
    )
    assert [r.policy for r in rows] == ["TURBO"] * 5 + ["D3"] * 5
    for row, bandwidth in zip(rows, bandwidths * 2, strict=True):
        allocation = bundle.allocate(bandwidth, rtt_ms)
        accuracy = float(np.mean([c.accuracy for c in allocation.services]))
        assert row.mean_accuracy == pytest.approx(accuracy, abs=1e-12)
        assert (row.note is None) == (allocation.note is None)
        assert (row.fallback is None) == (allocation.fallback is None)
        assert row.rtt_s == rtt_ms / 1e3


def test_simulation_uses_the_grid_rule(bundle: Bundle) -> None:
    """Found in review: simulate recompiled at the exact RTT (TURBO at 101 ms where the vehicle
    falls back to on-vehicle, and 30 ms curves where the vehicle uses 40 ms)."""
    services = bundle_services(bundle)
    bandwidths = [0.0, 150e6, 1e9, 3e9]
    grid = bundle.rtt_grid_ms
    mapped = simulate(services, baseline_policies(), bandwidths, [0.03, 0.101], grid)
    at_40 = simulate(services, baseline_policies(), bandwidths, [0.04], grid)
    exact = simulate(services, baseline_policies(), bandwidths, [0.03, 0.101])
    between = [r for r in mapped if r.rtt_s == 0.03]
    assert [r.mean_accuracy for r in between] == [r.mean_accuracy for r in at_40]
    assert all(r.grid_rtt_s == 0.04 and r.fallback is None for r in between)
    assert between[0].note == "RTT 30 ms is between grid points: used the curves for 40 ms"
    above = [r for r in mapped if r.rtt_s == 0.101]
    b0 = above[0].mean_accuracy
    assert all(r.mean_accuracy == pytest.approx(b0) and r.note is None for r in above)
    assert above[0].fallback == (
        "RTT 101 ms exceeds the bundle's grid (up to 100 ms): on-vehicle configurations"
    )
    assert all(r.note is None and r.fallback is None for r in exact)
    exact_above = {
        r.policy: r.mean_accuracy for r in exact if r.rtt_s == 0.101 and r.bandwidth_bps == 3e9
    }
    assert exact_above["TURBO"] > b0 + 0.01  # what the vehicle cannot do above its grid
    assert rtt_mapping(mapped) == (
        "RTTs between grid points used the next grid point's curves: 30 -> 40 ms; "
        "RTTs above the grid ran on the vehicle: 101 ms."
    )
    assert rtt_mapping(at_40) is None and rtt_mapping(exact) is None
    with pytest.raises(ValueError, match="RTT"):
        simulate(services, baseline_policies(), bandwidths, [-0.001], grid)
    assert mapped[0].to_dict()["note"] == between[0].note
    assert "note" not in at_40[0].to_dict() and "fallback" not in at_40[0].to_dict()


def test_bundle_compressed_reads_the_codec(bundle: Bundle) -> None:
    compressed = bundle_compressed(bundle)
    assert compressed("ed4-input-jpeg90") and compressed("ed2-image-png")
    assert not any(map(compressed, ("ed4-image-raw", "ed1-vehicle", "mtr-tracks-raw", "x")))


def test_figures_carry_the_bundles_provenance(bundle: Bundle, tmp_path: Path) -> None:
    services = bundle_services(bundle)
    rows = simulate(services, factor_policies(bundle_compressed(bundle)), [0.0, 1e9], [0.02])
    plot_policies(rows, tmp_path / "f.svg", bundle.accuracy_provenance())
    svg = (tmp_path / "f.svg").read_text()
    assert "stand-in" in svg and "total uplink bandwidth (Mbps)" in svg
    plot_heatmap(heatmap(services, [0.0, 1e9], [0.0, 0.02]), tmp_path / "h.png", "x")
    assert (tmp_path / "h.png").read_bytes().startswith(b"\x89PNG")


def test_maxmin_shares_water_fill_over_needs() -> None:
    from curves.simulate import maxmin_shares

    assert maxmin_shares(90.0, [10.0, 100.0, 100.0]) == [10.0, 40.0, 40.0]
    assert maxmin_shares(300.0, [10.0, 100.0, 50.0]) == [10.0, 100.0, 50.0]  # all needs met
    assert maxmin_shares(30.0, [50.0, 50.0, 50.0]) == [10.0, 10.0, 10.0]  # equal when all need more
    assert maxmin_shares(0.0, [0.0, 5.0]) == [0.0, 0.0]


def test_a_maxmin_split_gives_what_motion_leaves_to_the_cameras() -> None:
    """B1 with an equal split gives motion a third of the budget though MTR needs ~0.8 Mbps;
    max-min fair gives the rest to the cameras, so B1 reaches ED4 raw on two cameras sooner."""
    b1 = baseline_policies()[1:2]
    need = b_c(58.98, 45.1, 150.0)  # ed4-image-raw per camera
    mtr = b_c(0.1462, 45.86, 250.0)
    budget = [2 * need + mtr * 1.01]
    equal = simulate(SERVICES, b1, budget, [RTT])[0].mean_accuracy
    fair = simulate(SERVICES, b1, budget, [RTT], split="maxmin")[0].mean_accuracy
    assert equal == pytest.approx((0.401 * 2 + 0.3995) / 3)
    assert fair == pytest.approx((0.492 * 2 + 0.3995) / 3)
    with pytest.raises(ValueError, match="split"):
        simulate(SERVICES, b1, budget, [RTT], split="tcp")
