"""The statistics of analysis/stats.py against values computed by hand: the Wilson
score interval, the paired win rate with a diverged run, the common-set median,
the paper's order with a run that did not complete."""

from __future__ import annotations

import math

import pytest

from ffotsmc_cli.analysis.stats import (
    bootstrap_interval,
    common_set,
    median,
    order_holds,
    paired_wins,
    wilson_interval,
)

Z95 = 1.959963984540054  # the normal 97.5 % quantile


@pytest.mark.parametrize(
    "k, n, lo, hi",
    [
        # Wilson interval (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), by hand:
        # 21/34: p = 0.617647, z^2/n = 0.112984, centre = 0.674139 / 1.112984 = 0.605705,
        # sqrt(0.0069458 + 0.00083077) = 0.088185, half = 1.959964 * 0.088185 / 1.112984 = 0.155294.
        (21, 34, 0.450411, 0.760999),
        # 5/20: p = 0.25, z^2/n = 0.192073, centre = 0.346037 / 1.192073 = 0.290282,
        # sqrt(0.009375 + 0.0024009) = 0.108517, half = 0.212690 / 1.192073 = 0.178420.
        (5, 20, 0.111862, 0.468702),
        # 0/10: p = 0, centre = half = 0.192073 / 1.384146 = 0.138767 -> [0, 0.277533].
        (0, 10, 0.0, 0.277533),
        # 10/10: the mirror image of 0/10.
        (10, 10, 0.722467, 1.0),
    ],
)
def test_wilson_interval_matches_the_hand_computed_formula(k, n, lo, hi):
    got = wilson_interval(k, n)
    assert got[0] == pytest.approx(lo, abs=2e-6) and got[1] == pytest.approx(hi, abs=2e-6)


def test_wilson_interval_closed_form_at_several_shares():
    """The score interval solves |p - q| = z sqrt(q (1 - q) / n) for q: both ends satisfy it."""
    for k, n in ((1, 3), (7, 9), (50, 100), (3, 1000)):
        p = k / n
        for q in wilson_interval(k, n):
            if 0.0 < q < 1.0:
                assert abs(p - q) == pytest.approx(Z95 * math.sqrt(q * (1 - q) / n), rel=1e-12)


def test_wilson_interval_edges():
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0
    with pytest.raises(ValueError):
        wilson_interval(6, 5)


def test_paired_win_rate_with_a_diverged_run():
    """Five points. A beats B at 0 and 2, loses at 1; B diverged at 3 (A wins: a run that
    did not complete loses its pairing), both diverged at 4 (not counted), B was never
    run at 5 (left out): A wins 3 of 4 counted points, one point with neither."""
    a = {0: 1.0, 1: 3.0, 2: 0.5, 3: 2.0, 4: None, 5: 1.0}
    b = {0: 2.0, 1: 1.0, 2: 0.7, 3: math.nan, 4: None}
    assert paired_wins(a, b, range(6)) == (3, 4, 1)
    # the other way round: B wins only point 1; A's divergence would be B's win
    assert paired_wins(b, a, range(6)) == (1, 4, 1)
    a[0] = None  # A diverges at 0 too: now B wins there
    assert paired_wins(a, b, range(6)) == (2, 4, 1)


def test_exact_tie_is_a_win_for_neither():
    assert paired_wins({0: 1.0}, {0: 1.0}, [0]) == (0, 1, 0)


def test_order_holds_with_a_run_that_did_not_complete_ranked_last():
    assert order_holds([1.0, 2.0, 3.0])
    assert not order_holds([1.0, 3.0, 2.0])
    assert order_holds([1.0, 2.0, None])  # the last diverged: it ranks last, the order holds
    assert not order_holds([1.0, None, 3.0])  # the middle one diverged: it ranks last, not second
    assert not order_holds([1.0, None, None])  # two tied last: no strict order
    assert not order_holds([1.0, 1.0, 2.0])  # a tie is not "lower"


def test_common_set_median():
    """Per-variant medians over different subsets can disagree with the common-set ones:
    A completed at points 0-4, B at 0-2 only (diverged at 3 and 4). Per variant:
    median(A) = median(1, 2, 3, 10, 11) = 3, median(B) = median(4, 5, 6) = 5; on the
    common set {0, 1, 2}: median(A) = median(1, 2, 3) = 2, median(B) = 5."""
    a = {0: 1.0, 1: 2.0, 2: 3.0, 3: 10.0, 4: 11.0}
    b = {0: 4.0, 1: 5.0, 2: 6.0, 3: None, 4: math.nan}
    assert median(v for v in a.values()) == 3.0
    assert median(v for v in b.values() if v is not None and math.isfinite(v)) == 5.0
    common = common_set({"A": a, "B": b})
    assert common == [0, 1, 2]
    assert median(a[p] for p in common) == 2.0 and median(b[p] for p in common) == 5.0
    assert common_set({"A": a, "B": {}}) == [] and math.isnan(median([]))


def test_bootstrap_interval_brackets_and_degenerates():
    import numpy as np

    vals = np.array([1.0, 2.0, 3.0, 4.0, 100.0])
    lo, hi = bootstrap_interval(vals, np.median, seed=1)
    assert 1.0 <= lo <= 3.0 <= hi <= 100.0
    assert bootstrap_interval(np.array([2.0, 2.0]), np.median, seed=1) == (2.0, 2.0)


def _store_with_a_diverged_run(tmp_path, grid: bool):
    """Three points x (FFOTSMCSPO, TSMCSPO, SMCSPO), joint1 MAEs chosen by hand; TSMCSPO
    diverged at point 1, SMCSPO crashed at point 2 (a worker's fault, not counted)."""
    import json
    from types import SimpleNamespace

    from ffotsmc_cli.sweep.store import ResultStore

    meta = {
        "name": "t",
        "fingerprint": "x",
        "variants": json.dumps(["FFOTSMCSPO", "TSMCSPO", "SMCSPO"]),
        "grid_axes": json.dumps(["a"] if grid else []),
        "random_axes": json.dumps([] if grid else ["b"]),
        "samples": "1",
    }
    pts = [SimpleNamespace(index=i, grid=i, draw=0, seed=i, params={"a": i}) for i in range(3)]
    store = ResultStore.create(tmp_path / ("g.sqlite" if grid else "r.sqlite"), meta, pts)
    table = {
        (0, "FFOTSMCSPO"): ("completed", 1.0),
        (0, "TSMCSPO"): ("completed", 2.0),
        (0, "SMCSPO"): ("completed", 3.0),
        (1, "FFOTSMCSPO"): ("completed", 4.0),
        (1, "TSMCSPO"): ("diverged", 0.1),  # a partial run's MAE, not a result
        (1, "SMCSPO"): ("completed", 6.0),
        (2, "FFOTSMCSPO"): ("completed", 9.0),
        (2, "TSMCSPO"): ("completed", 8.0),
        (2, "SMCSPO"): ("crashed", math.nan),
    }
    for (p, v), (status, x) in table.items():
        store.add({"point": p, "variant": v, "seed": p, "status": status, "mae": {"joint1": x}})
    return store


def test_report_counts_a_diverged_run_as_a_loss_and_gives_common_set_medians(tmp_path):
    from ffotsmc_cli.sweep.report import build_report, render_report

    store = _store_with_a_diverged_run(tmp_path, grid=False)
    rep = build_report(store)
    # FFOTSMCSPO vs TSMCSPO: point 0 FF wins (1 < 2), point 1 TS diverged (FF wins),
    # point 2 TS wins (8 < 9): 2 of 3. Wilson by hand: z^2/n = 1.280486, centre =
    # (0.666667 + 0.640243) / 2.280486 = 0.573084, half = 1.959964 sqrt(0.0740741 +
    # 0.1067072) / 2.280486 = 0.365424. The ratio only where both completed:
    # sqrt(1/2 * 9/8) = 0.75.
    k, n, neither, lo, hi, n_both = rep.wins[("FFOTSMCSPO", "TSMCSPO")]["joint1"]
    assert (k, n, neither, n_both) == (2, 3, 0, 2)
    assert (lo, hi) == pytest.approx((0.207660, 0.938508), abs=2e-6)
    assert rep.pairs[("FFOTSMCSPO", "TSMCSPO")]["joint1"][2] == pytest.approx(0.75)
    # TSMCSPO vs SMCSPO: point 0 TS wins, point 1 TS diverged (loses), point 2 SMCSPO
    # crashed (not counted): 1 of 2.
    assert rep.wins[("TSMCSPO", "SMCSPO")]["joint1"][:3] == (1, 2, 0)
    # The paper's order FF < TS < S: judged at points 0 and 1 (point 2 has a crash);
    # it holds at 0; at 1 TSMCSPO ranks last, so not: 1 of 2.
    assert rep.ranking["joint1"] == (2, 0.5) and rep.ranking_ci["joint1"][:2] == (1, 2)
    # Medians: per variant over completed runs, and on the common set {0} (every variant
    # completed only at point 0).
    assert rep.medians["FFOTSMCSPO"]["joint1"][:2] == (3, 4.0)
    assert rep.medians["TSMCSPO"]["joint1"][:2] == (2, 5.0)
    assert rep.common_medians["FFOTSMCSPO"]["joint1"][:2] == (1, 1.0)
    assert rep.common_medians["SMCSPO"]["joint1"][:2] == (1, 3.0)
    assert rep.losses == {"FFOTSMCSPO": 0, "TSMCSPO": 1, "SMCSPO": 0}
    text = render_report(rep, "text")
    assert "1 runs did not complete" in text and "ranks last" in text
    assert "share of points" in text and "designed cells" not in text
    assert "2/3 = 67 % [21, 94]" in text
    store.close()


def test_grid_shares_are_labelled_as_shares_of_designed_cells(tmp_path):
    import json

    from ffotsmc_cli.sweep.report import build_report, render_report

    store = _store_with_a_diverged_run(tmp_path, grid=True)
    rep = build_report(store)
    assert rep.share_label == "share of designed cells"
    text = render_report(rep, "markdown")
    assert "share of designed cells" in text and "designed, not sampled" in text
    assert json.loads(render_report(rep, "json"))["share_kind"] == "share of designed cells"
    store.close()


def test_spearman_against_scipy_and_the_bonett_wright_interval_by_hand():
    import scipy.stats

    from ffotsmc_cli.sweep.report import spearman

    xs = [0.3, 1.2, 0.7, 2.5, 1.9, 0.1, 3.3, 2.2]
    ys = [1.0, 2.0, 2.0, 5.0, 3.0, 0.5, 4.0, 6.0]  # a tie in ys
    n, rho, lo, hi = spearman(xs, ys)
    assert n == 8 and rho == pytest.approx(scipy.stats.spearmanr(xs, ys).statistic, rel=1e-14)
    se = math.sqrt((1 + rho**2 / 2) / (n - 3))
    assert (lo, hi) == pytest.approx(
        (math.tanh(math.atanh(rho) - 1.959964 * se), math.tanh(math.atanh(rho) + 1.959964 * se))
    )
    assert math.isnan(spearman([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])[1])  # below four points
    assert spearman([1.0, 2.0, 3.0, 4.0], [4.0, 3.0, 2.0, 1.0])[1:] == (-1.0, -1.0, -1.0)
