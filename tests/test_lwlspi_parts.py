"""The building blocks: box minimiser, centre allocation, dependent features."""

import warnings

import numpy as np
import pytest
from helpers import pendulum_data

from lwlspi import LWLSPI, DataWeightWarning, box_minimise
from lwlspi.improvement import blended_quadratic_value, clip_minimise
from lwlspi.weights import (
    allocate_centres,
    allocate_centres_sequential,
    blended_products,
    in_blocks,
    leading_columns,
    normalised_weights,
    product_rows,
    raw_activation,
    successor_product,
    successor_rows,
    successor_weights,
)


def random_quadratics(rng, n, Q, kind):
    B = rng.normal(size=(n, Q, Q))
    if kind == "definite":
        H = B @ np.swapaxes(B, 1, 2) + 0.1 * np.eye(Q)
    elif kind == "indefinite":
        H = B + np.swapaxes(B, 1, 2)
    else:  # singular (rank one or zero)
        v = rng.normal(size=(n, Q, 1)) * rng.integers(0, 2, (n, 1, 1))
        H = v @ np.swapaxes(v, 1, 2) * rng.choice([-1, 1], (n, 1, 1))
    g = rng.normal(scale=3.0, size=(n, Q))
    return H, g


@pytest.mark.parametrize("Q", [1, 2])
@pytest.mark.parametrize("kind", ["definite", "indefinite", "singular"])
def test_box_minimiser_is_never_worse_than_a_fine_grid(Q, kind):
    rng = np.random.default_rng(10 + Q)
    n = 40
    H, g = random_quadratics(rng, n, Q, kind)
    lo, hi = np.array([-1.0, -0.5])[:Q], np.array([2.0, 1.5])[:Q]
    u = box_minimise(H, g, lo, hi)
    assert np.all((u >= lo) & (u <= hi))
    f_box = blended_quadratic_value(H, g, u)
    axes = [np.linspace(lo[i], hi[i], 2001 if Q == 1 else 301) for i in range(Q)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, Q)
    for m in range(n):
        f_grid = 0.5 * np.einsum("gi,ij,gj->g", grid, H[m], grid) + grid @ g[m]
        assert f_box[m] <= f_grid.min() + 1e-10 * (1 + np.abs(f_grid).max())


def test_box_minimiser_for_three_inputs_beats_random_points():
    rng = np.random.default_rng(3)
    H, g = random_quadratics(rng, 30, 3, "indefinite")
    lo, hi = -np.ones(3), np.ones(3)
    f_box = blended_quadratic_value(H, g, box_minimise(H, g, lo, hi))
    pts = rng.uniform(-1, 1, (20000, 3))
    pts = np.concatenate([pts, np.stack(np.meshgrid(*[[-1.0, 1.0]] * 3), -1).reshape(-1, 3)])
    for m in range(30):
        f = 0.5 * np.einsum("gi,ij,gj->g", pts, H[m], pts) + pts @ g[m]
        assert f_box[m] <= f.min() + 1e-10


def test_box_equals_clipped_stationary_point_when_it_is_inside():
    rng = np.random.default_rng(4)
    H, g = random_quadratics(rng, 50, 2, "definite")
    g *= 0.01
    lo, hi = -10 * np.ones(2), 10 * np.ones(2)
    np.testing.assert_allclose(box_minimise(H, g, lo, hi), clip_minimise(H, g, lo, hi), atol=1e-10)


def test_clip_is_the_literal_stationary_point_then_clipped():
    H = np.array([[[-2.0]], [[0.0]], [[4.0]]])
    g = np.array([[1.0], [1.0], [-40.0]])
    np.testing.assert_array_equal(clip_minimise(H, g, [-5.0], [5.0]), [[0.5], [0.0], [5.0]])


@pytest.mark.parametrize("sigma2", [0.125, [0.05, 2.0]])
def test_blockwise_allocation_equals_the_sequential_pass(sigma2):
    y = pendulum_data(np.random.default_rng(6), n_episodes=4, n_steps=300)[0]
    inv = 1.0 / np.broadcast_to(np.asarray(sigma2, float), (2,))
    seq = allocate_centres_sequential(y, inv, 0.03)
    assert seq.shape[0] > 10
    for block in (1, 7, 64, 512, 5000):
        np.testing.assert_array_equal(allocate_centres(y, inv, 0.03, block=block), seq)


@pytest.mark.parametrize("weights", [normalised_weights, raw_activation])
def test_successor_weights_copied_from_the_next_row_are_the_bytes_computed(weights):
    """Successors that are the next row's y (episodes) take its row of W_y; the others are
    computed. Either way the bytes of computing every row: also for rows that compare equal
    but are other bytes (-0.0 and 0.0), NaN rows, no shared row, one row and none."""
    rng = np.random.default_rng(11)
    y, _, y_next = pendulum_data(rng, n_episodes=3, n_steps=200)[:3]
    assert np.mean(np.all(y_next[:-1] == y[1:], axis=1)) > 0.99  # the case this is for
    y, y_next = y.copy(), y_next.copy()
    y[50], y_next[49] = [0.0, 1.0], [-0.0, 1.0]  # equal as numbers, not as bytes
    y[80], y_next[79] = [np.nan, 1.0], [np.nan, 1.0]
    centres, inv = y[::37].copy(), np.array([8.0, 0.5])
    cases = [(y, y_next), (y, y_next[::-1].copy()), (y[:1], y_next[:1]), (y[:0], y_next[:0])]
    for a, b in cases:
        with np.errstate(invalid="ignore"):
            W_y = in_blocks(weights, a, centres, inv)
            expected = in_blocks(weights, b, centres, inv)
            got = successor_weights(weights, a, b, W_y, centres, inv, elements=1 << 10)
        assert got.shape == expected.shape and got.tobytes() == expected.tobytes()


@pytest.mark.parametrize("N", [1, 2, 17, 31, 32, 33, 600, 1003, 8000, 8001, 16017])
def test_products_from_the_next_row_are_the_bytes_of_the_whole_product(N):
    """The fit's products at the successors are read off the product at the data (rows i + 1),
    and the TD error's (N, K) @ (K, M) off the first M columns of the wider product; the rows
    in between and at the end are computed in products tiled as the whole one is. On OpenBLAS
    (the pinned kernels) each gives the bytes of the straightforward product, which the
    committed numbers were computed with: a failure here means they would move by rounding."""
    rng = np.random.default_rng(N)
    y, _, y_next = pendulum_data(rng, n_episodes=max(1, N // 150 + 1), n_steps=150)[:3]
    y, y_next = y[:N], y_next[:N].copy()
    if N > 40:
        y_next[rng.choice(N - 1, N // 100 + 1, replace=False)] += 0.01  # successors that are not the next row
    for K, M, T in ((5, 6, 3), (84, 15, 3), (131, 15, 6), (252, 21, 4)):
        centres = rng.uniform(-3, 3, (K, 2))
        W_y = in_blocks(normalised_weights, y, centres, np.array([1.0, 0.2]))
        W_next = successor_weights(normalised_weights, y, y_next, W_y, centres, np.array([1.0, 0.2]))
        theta, table = rng.standard_normal((K, M)), rng.standard_normal((K, T))
        B = np.concatenate([theta, table], axis=1)
        at_y = W_y @ B
        shared = successor_rows(y, y_next)
        assert successor_product(at_y, W_next, B, shared).tobytes() == (W_next @ B).tobytes()
        assert leading_columns(at_y, W_y, theta).tobytes() == (W_y @ theta).tobytes()
        rows = np.sort(rng.choice(N, min(N, 23), replace=False))
        assert product_rows(W_next, B, rows).tobytes() == (W_next @ B)[rows].tobytes()
        # both ways of blended_products: episode data, and the same transitions in no order
        order = rng.permutation(N)
        for a, b in ((W_y, W_next), (W_y[order], W_next[order])):
            s = shared if b is W_next else successor_rows(y[order], y_next[order])
            got_next, got_at = blended_products(a, b, theta, table, s)
            assert got_next.tobytes() == (b @ B).tobytes() and got_at.tobytes() == (a @ theta).tobytes()
    if N > 40:
        assert 0 < shared.sum() < N - 1 and successor_rows(y[order], y_next[order]).sum() < N / 2


def test_allocation_covers_every_datum_and_centres_do_not_cover_each_other():
    y = pendulum_data(np.random.default_rng(7))[0]
    inv = np.full(2, 1 / 0.125)
    c = allocate_centres(y, inv, 0.03)
    d2 = ((y[:, None, :] - c[None]) ** 2 * inv).sum(-1)
    assert np.all(np.exp(-0.5 * d2).max(axis=1) > 0.03 - 1e-12)
    dc = ((c[:, None, :] - c[None]) ** 2 * inv).sum(-1)
    np.fill_diagonal(dc, np.inf)
    assert np.all(np.exp(-0.5 * dc) <= 0.03 + 1e-12)


def circle_data(rng, n=600):
    """A handle on a circle: y = (r_x, r_y, rdot_x, rdot_y) has r.r = const and r.rdot = 0."""
    q = rng.uniform(0, 1.5, n)
    qd = rng.uniform(-1, 1, n)
    u = rng.uniform(-2, 2, (n, 1))
    qn, qdn = q + 0.05 * qd, qd + 0.05 * (u[:, 0] - 0.5 * qd)

    def obs(q, qd):
        return 0.8 * np.column_stack([np.cos(q), np.sin(q), -np.sin(q) * qd, np.cos(q) * qd])

    j = (q - 1.2) ** 2 + 0.1 * qd**2 + 0.01 * u[:, 0] ** 2
    return obs(q, qd), u, obs(qn, qdn), j


@pytest.mark.parametrize("ridge", [1e-8, 0.0])
@pytest.mark.parametrize("case", ["cos_sin", "circle"])
def test_dependent_features_give_the_same_policy_from_two_formations_of_A(case, ridge):
    rng = np.random.default_rng(8)
    if case == "cos_sin":  # c^2 + s^2 = 1
        y, u, yn, j = pendulum_data(rng, obs="cos_sin")
        kw = dict(sigma2=1.0, w_min=0.1, u_min=[-5.0], u_max=[5.0])
    else:  # r.r = const and r.rdot = 0
        y, u, yn, j = circle_data(rng)
        kw = dict(sigma2=0.3, w_min=0.2, u_min=[-2.0], u_max=[2.0])
    fits = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        for acc in ("matmul", "einsum"):
            fits[acc] = LWLSPI(gamma=0.9, max_iter=3, accumulation=acc, ridge=ridge, **kw).fit(y, u, yn, j)
        again = LWLSPI(gamma=0.9, max_iter=3, ridge=ridge, **kw).fit(y, u, yn, j)
    a, b = fits["matmul"], fits["einsum"]
    if ridge == 0.0:  # without a ridge every A_k is exactly singular and the SVD says so
        assert all(h["n_rank_deficient"] == a.centres_.shape[0] for h in a.history_)
    span = kw["u_max"][0] - kw["u_min"][0]
    np.testing.assert_allclose(a.policy(y), b.policy(y), atol=1e-8 * span)
    np.testing.assert_allclose(a.theta_, b.theta_, rtol=0, atol=1e-6 * np.abs(b.theta_).max())
    # and reproducible: the same formation twice gives the same bytes
    np.testing.assert_array_equal(again.theta_, a.theta_)


@pytest.mark.parametrize("N", [7, 32768 + 17])
@pytest.mark.parametrize("M, C", [(10, 4), (28, 15), (6, 1)])
@pytest.mark.parametrize("K", [1, 13])
@pytest.mark.parametrize("layout", ["rows", "transposed view"])
@pytest.mark.parametrize("orders", ["CC", "FF", "CF", "FC"])
@pytest.mark.parametrize("block", [None, 1000])
def test_weighted_outer_gives_the_bytes_of_the_sample_major_products(N, M, C, K, layout, orders, block):
    # weighted_outer forms its products feature-major (M, C, rows), for speed; the committed
    # results were computed from the sample-major products P[n, :, None] * Pcols[n, None, :]
    # in the same blocks of rows, and must not move by a bit, for one model (a matrix-vector
    # product in BLAS) or many, and features in either memory order (quadratic_features gives
    # column-major ones; a column selection of them is row-major), in blocks of the in-memory
    # pass's rows (block None) or of the chunked pass's (ChunkKernel.outer)
    from lwlspi import lstd

    rng = np.random.default_rng(N + 100 * M + C + 7 * K)
    W = rng.random((K, N)) if layout == "rows" else np.ascontiguousarray(rng.random((N, K))).T
    W[:, ::7] *= 1e-30  # weights far from a centre
    P = np.asarray(rng.normal(size=(N, M)), order=orders[0])
    Pcols = np.asarray(rng.normal(size=(N, C)) * 1e3, order=orders[1])
    rows = lstd._CHUNK if block is None else block
    kw = {} if block is None else {"block": block}
    want = np.zeros((K, M * C))
    for s in range(0, N, rows):
        e = min(s + rows, N)
        want += W[:, s:e] @ (P[s:e, :, None] * Pcols[s:e, None, :]).reshape(e - s, M * C)
    got = lstd.weighted_outer(W, P, Pcols, **kw)
    assert got.shape == (K, M, C)
    np.testing.assert_array_equal(got, want.reshape(K, M, C))
    # the caller's feature-major copy of P (LSTDAccumulator keeps one) changes nothing
    np.testing.assert_array_equal(lstd.weighted_outer(W, P, Pcols, np.ascontiguousarray(P.T), **kw), got)
    np.testing.assert_allclose(got, np.einsum("kn,ni,nj->kij", W, P, Pcols), rtol=1e-9,
                               atol=1e-9 * np.abs(got).max())


def test_the_rank_test_is_the_singular_values_decision_with_the_svd_only_where_the_bound_is_open():
    # rank_deficient settles a system as full rank from cond_2 <= ||A||_F ||A^-1||_F and leaves
    # the rest to the SVD: its decision must be the SVD's for every system, including those
    # whose smallest singular value is within rounding of rcond * s_max, exactly singular,
    # zero or not finite; and it must settle the well-conditioned ones without the SVD
    from lwlspi import lstd

    rng = np.random.default_rng(11)
    M, rcond = 15, 1e-10
    small = [1.0, 1e-3, 1e-6, 1e-8, 2.5e-9, 1e-9, 4e-10, 2e-10, 1.2e-10, 1.0001e-10, 1e-10,
             0.9999e-10, 8e-11, 1e-11, 1e-13, 1e-16]
    stacks = []
    for s_min in small:
        Q1, _ = np.linalg.qr(rng.normal(size=(6, M, M)))
        Q2, _ = np.linalg.qr(rng.normal(size=(6, M, M)))
        s = np.geomspace(1.0, s_min, M)
        stacks.append(np.einsum("kij,j,klj->kil", Q1, s, Q2) * rng.uniform(0.1, 10.0, size=(6, 1, 1)))
    As = np.concatenate(stacks)
    As[4, :, 1] = As[4, :, 0]  # dependent columns (rank deficient; an LU of rounding-sized pivots)
    As[7, 2, 2] = np.nan
    want = ~np.all((sv := np.linalg.svd(np.nan_to_num(As), compute_uv=False)) > rcond * sv[:, :1], axis=1)
    want[7] = True  # the NaN system goes to the SVD (which fails on it): checked apart below
    finite = np.isfinite(As).all(axis=(1, 2))
    svd_rows = []
    real_svd = np.linalg.svd

    def counting_svd(a, *args, **kw):
        svd_rows.append(a.shape[0])
        return real_svd(a, *args, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(np.linalg, "svd", counting_svd)
        got = lstd.rank_deficient(As[finite], rcond)
    np.testing.assert_array_equal(got, want[finite])
    assert 0 < got.sum() < got.size  # both kinds are there
    full_rank_by_far = np.r_[[np.repeat(s_min >= 1e-8, 6) for s_min in small]].reshape(-1)[finite]
    assert svd_rows and svd_rows[0] <= got.size - full_rank_by_far.sum()  # those never reach the SVD
    with pytest.raises(np.linalg.LinAlgError):
        lstd.rank_deficient(As[7:8], rcond)  # as the SVD alone: a NaN system is an error, not a rank
    # an exactly singular LU (a model without data and no ridge: numpy's inverse fails for the
    # whole stack): the SVD decides all
    sing = np.concatenate([np.zeros((1, M, M)), As[:2], As[-2:]])
    np.testing.assert_array_equal(lstd.rank_deficient(sing, rcond), [True, False, False, True, True])


@pytest.mark.parametrize("singular", ["lstsq", "solve"])
def test_systems_built_once_solve_every_b_as_a_fresh_solve_does(singular):
    # evaluation="blended" solves one set of A_k for a new b at every iteration: the scaled
    # systems, their rank test and SVD are kept, and each solve must give the bytes of a fresh
    # solve_models, including rank-deficient and zero-weight models
    from lwlspi.lstd import ScaledSystems, solve_models

    rng = np.random.default_rng(5)
    K, M = 9, 6
    B = rng.normal(size=(K, M, M))
    A = B @ np.swapaxes(B, 1, 2)
    A[2, :, 0] = A[2, :, 1]  # two equal columns: rank deficient
    A[2, 0, :] = A[2, 1, :]
    A[5] = 0.0               # a model without data
    diag = np.abs(np.einsum("kii->ki", A))
    deficient = {}
    for ridge in (0.0, 1e-8):
        systems = ScaledSystems(A, diag, ridge, 1e-10, singular)
        for _ in range(4):
            b = rng.normal(size=(K, M))
            got, n_got = systems.solve(b)
            want, n_want = solve_models(A, b, diag, ridge, 1e-10, singular)
            np.testing.assert_array_equal(got, want)
            assert n_got == n_want
            deficient[ridge] = n_got
    assert deficient[0.0] == 2  # without a ridge the dependent and the empty model take the SVD
