"""Protocol lasa-v1 and periodic metrics against cases computed by hand."""

import numpy as np
import pytest

from learn import metrics as M


def test_quad_area_unit_square_any_orientation():
    a, b, c, d = [np.array([p], float) for p in ((0, 0), (1, 0), (1, 1), (0, 1))]
    assert M.quad_areas(a, b, c, d)[0] == pytest.approx(1.0)
    assert M.quad_areas(d, c, b, a)[0] == pytest.approx(1.0)     # clockwise: same area


def test_quad_area_degenerate_triangle():
    # x_{k+1} == x̂_{k+1}: the quad is the triangle (0,0),(2,0),(0,1) of area 1
    a, b, c, d = [np.array([p], float) for p in ((0, 0), (2, 0), (2, 0), (0, 1))]
    assert M.quad_areas(a, b, c, d)[0] == pytest.approx(1.0)


def test_quad_area_bow_tie_counts_both_lobes():
    # demo (0,0)->(2,2), reproduction (0,2)->(2,0): the segments cross at (1,1).
    # Plain shoelace gives 0; the two triangles (0,0),(1,1),(0,2) and (1,1),(2,2),(2,0) give 1 + 1.
    a, b, c, d = [np.array([p], float) for p in ((0, 0), (2, 2), (2, 0), (0, 2))]
    assert M.quad_areas(a, b, c, d)[0] == pytest.approx(2.0)


def test_quad_area_bow_tie_of_the_rungs():
    # rungs b->c and d->a cross: a=(0,0) b=(2,0) c=(0,2) d=(2,2): lobes (0,0),(2,0),(1,1) and (1,1),(0,2),(2,2)
    a, b, c, d = [np.array([p], float) for p in ((0, 0), (2, 0), (0, 2), (2, 2))]
    assert M.quad_areas(a, b, c, d)[0] == pytest.approx(2.0)


def test_quad_area_3d_square():
    a, b, c, d = [np.array([p], float) for p in ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1))]
    assert M.quad_areas(a, b, c, d)[0] == pytest.approx(1.0)


def test_sea_parallel_lines():
    # demo along y=0, reproduction along y=1, x from 0 to 3: a 3 x 1 band
    x = np.stack([np.arange(4.0), np.zeros(4)], axis=1)
    xh = x + [0.0, 1.0]
    assert M.swept_error_area(x, xh) == pytest.approx(3.0)
    assert M.swept_error_area(x, x) == 0.0


def test_sea_crossing_reproduction():
    # demo (0,0)->(2,0)->(4,0); reproduction (0,1)->(2,-1)->(4,1): two bow-ties of 2 x (1/2 · 1 · 1) each
    x = np.array([[0, 0], [2, 0], [4, 0]], float)
    xh = np.array([[0, 1], [2, -1], [4, 1]], float)
    assert M.swept_error_area(x, xh) == pytest.approx(2.0)


def test_dtw_three_samples_by_hand():
    # a = 0,1,2 and b = 0,2,2 on a line. Cost |a_i - b_j| = [[0,2,2],[1,1,1],[2,0,0]];
    # accumulated: row1 0,2,4; row2 1,1,2; row3 3,1,1 -> DTW = 1
    a = np.array([[0, 0], [1, 0], [2, 0]], float)
    b = np.array([[0, 0], [2, 0], [2, 0]], float)
    assert M.dtw_distance(a, b) == pytest.approx(1.0)
    assert M.dtwd(a, b) == pytest.approx(1.0 / 3.0)


def test_dtw_time_shift_is_free_and_offset_is_not():
    a = np.array([[0, 0], [1, 0], [1, 0], [2, 0]], float)
    b = np.array([[0, 0], [1, 0], [2, 0], [2, 0]], float)
    assert M.dtw_distance(a, b) == pytest.approx(0.0)
    assert M.dtw_distance(a, a + [0.0, 0.5]) == pytest.approx(4 * 0.5)


def _plain_dtw(a: np.ndarray, b: np.ndarray) -> float:
    C = np.linalg.norm(a[:, None] - b[None], axis=2)
    D = np.full((len(a) + 1, len(b) + 1), np.inf)
    D[0, 0] = 0
    for i in range(1, len(a) + 1):
        for j in range(1, len(b) + 1):
            D[i, j] = C[i - 1, j - 1] + min(D[i - 1, j], D[i, j - 1], D[i - 1, j - 1])
    return float(D[-1, -1])


@pytest.mark.parametrize("n,m,d", [(7, 5, 2), (5, 7, 2), (1, 6, 3), (6, 1, 1), (1, 1, 2), (30, 30, 3)])
def test_dtw_matches_plain_recursion_on_random_curves(n, m, d):
    rng = np.random.default_rng(n * 100 + m)
    a, b = rng.normal(size=(n, d)), rng.normal(size=(m, d))
    assert M.dtw_distance(a, b) == pytest.approx(_plain_dtw(a, b), rel=1e-12)


def test_dtw_of_a_batch_is_each_pair_s_own():
    rng = np.random.default_rng(3)
    xs = [rng.normal(size=(n, 2)) for n in (12, 12, 9, 12)]
    xhs = [rng.normal(size=(n, 2)) for n in (12, 12, 9, 10)]       # two pairs of one shape, two of others
    assert M.dtwds(xs, xhs) == pytest.approx([_plain_dtw(x, xh) / len(x) for x, xh in zip(xs, xhs)], rel=1e-12)


def test_vrmse_and_final_error_by_hand():
    t = np.array([0.0, 1.0, 2.0])
    x = np.array([[0, 0], [1, 0], [2, 0]], float)           # v = (1, 0) at every sample
    assert M.vrmse(lambda p: np.zeros_like(p), x, t) == pytest.approx(1.0)
    assert M.vrmse(lambda p: np.tile([1.0, 0.0], (len(p), 1)), x, t) == pytest.approx(0.0)
    assert M.final_error(x, x + [3.0, 4.0]) == pytest.approx(5.0)


def test_scale_convention_multiplies_sea_by_scale_squared():
    t = np.linspace(0, 1, 50)
    x = np.stack([1 - t, np.sin(3 * t)], axis=1)
    field = lambda p: -p  # noqa: E731
    m1 = M.discrete_metrics(field, [x], [t], np.zeros(2), convergence=False)
    m100 = M.discrete_metrics(field, [x], [t], np.zeros(2), scale=100.0, convergence=False)
    assert m100.sea == pytest.approx(1e4 * m1.sea, rel=1e-9)
    assert m100.vrmse == pytest.approx(100 * m1.vrmse, rel=1e-9)
    assert m100.dtwd == pytest.approx(m1.dtwd, rel=1e-12)


def test_grid_starts_enlarged_box():
    s = M.grid_starts(np.array([0.0, 0.0]), np.array([10.0, 20.0]))
    assert s.shape == (100, 2)
    assert s.min(axis=0) == pytest.approx([-1.0, -2.0])
    assert s.max(axis=0) == pytest.approx([11.0, 22.0])


def test_grid_convergence_stable_and_unstable_fields():
    t = np.linspace(0, 2, 201)
    x = np.stack([np.linspace(-50, 0, 201), np.linspace(30, 0, 201)], axis=1)
    assert M.grid_convergence(lambda p: -3 * p, [x], [t], np.zeros(2)).fraction == 1.0
    # a saddle: only starts on the stable axis converge
    saddle = lambda p: p * np.array([-3.0, 3.0])  # noqa: E731
    assert M.grid_convergence(saddle, [x], [t], np.zeros(2)).fraction < 0.2


def test_cycle_distance_concentric_circles():
    th = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    circle = np.stack([np.cos(th), np.sin(th)], axis=1)
    mean, mx = M.cycle_distance(1.1 * circle, circle)
    assert mean == pytest.approx(0.1, abs=1e-3) and mx == pytest.approx(0.1, abs=1e-3)
    assert M.cycle_size(circle) == pytest.approx(2.0, rel=1e-3)


def test_demo_period_of_a_circle():
    t = np.linspace(0, 6, 600)
    x = np.stack([np.cos(2 * np.pi * t / 2.0), np.sin(2 * np.pi * t / 2.0)], axis=1)
    assert M.demo_period([x], [t], np.zeros(2)) == pytest.approx(2.0, rel=1e-3)


def test_periodic_metrics_on_a_hopf_oscillator():
    # ṙ = r(1 - r²), θ̇ = 2π: the unit circle with period 1, reached from everywhere but r = 0
    def hopf(p):
        r2 = (p * p).sum(1, keepdims=True)
        rot = np.stack([-p[:, 1], p[:, 0]], axis=1)
        return p * (1 - r2) + 2 * np.pi * rot
    th = np.linspace(0, 2 * np.pi, 500, endpoint=False)
    circle = np.stack([np.cos(th), np.sin(th)], axis=1)
    m = M.periodic_metrics(hopf, circle, 1.0, circle, 1.1)
    assert m.cycle_mean < 1e-3 and m.period_error == pytest.approx(0.1)
    assert m.period_error_pct == pytest.approx(100 * 0.1 / 1.1)
    assert m.reach_fraction == 1.0 and 0 <= m.reach_time_median <= m.reach_time_max < 10


def test_cycle_reach_stops_a_start_once_there_with_the_verdicts_and_times_of_one_long_integration():
    """A Hopf oscillator (r' = r(1 − r²), θ' = 2π): every start but the centre reaches the unit circle.
    The chunked, early-stopping reach equals the brute force: all steps, every state tested."""
    from learn.rollout import rk4

    def hopf(x):
        r2 = (x * x).sum(1, keepdims=True)
        return x * (1 - r2) + 2 * np.pi * x[:, ::-1] * np.array([-1.0, 1.0])

    circle = np.stack([np.cos(np.linspace(0, 2 * np.pi, 400, endpoint=False)),
                       np.sin(np.linspace(0, 2 * np.pi, 400, endpoint=False))], 1)
    for field, periods in ((hopf, 10.0), (hopf, 0.3), (lambda x: np.zeros_like(x), 10.0)):
        reached, first = M.cycle_reach(field, circle, circle, 1.0, n_starts=30, periods=periods)
        starts = np.array([0.0, 0.0]) + (np.random.default_rng(0).random((30, 2)) - 0.5) * 2.0 * 2.0
        traj = rk4(field, starts, np.full(int(periods * 200), 1.0 / 200))
        d = M.curve_distances(traj.reshape(-1, 2), M.resample_closed(circle, 2.0 / 4000)).reshape(traj.shape[:2])
        within = d <= 0.01 * 2.0
        np.testing.assert_array_equal(reached, within.any(0))
        np.testing.assert_array_equal(first, np.where(within.any(0), within.argmax(0) * (1.0 / 200), np.inf))
    assert M.cycle_reach(hopf, circle, circle, 1.0, n_starts=30)[0].all()


def test_box_convergence_gives_the_same_verdict_on_any_number_of_threads():
    """Each start is integrated on its own, so splitting the starts between threads changes nothing, to the bit."""
    from learn.discrete import DiscreteConfig, DiscreteField

    rng = np.random.default_rng(4)
    D, Dg = 40, 16
    field = DiscreteField(DiscreteConfig(dim=3, k=0.3), {
        "C": rng.normal(size=(D, 3)), "S": rng.uniform(0.05, 0.5, D), "W": 5 * rng.normal(size=(D, 3)),
        "Om": 3 * rng.normal(size=(Dg, 3)), "b": rng.uniform(0, 2 * np.pi, Dg), "a": 2 * rng.normal(size=Dg)})
    lo, hi, target = -np.ones(3), np.ones(3), np.zeros(3)
    one = M.box_convergence(field.velocity, lo, hi, 2.0, 0.01, target, tol=1e-3, n=6)
    for workers in (2, 3):
        many = M.box_convergence(field.velocity, lo, hi, 2.0, 0.01, target, tol=1e-3, n=6, workers=workers)
        assert many == one
    assert one.starts == 216 and 0.0 < one.max_final_distance
