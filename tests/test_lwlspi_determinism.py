"""Bit-level determinism: the closed-form Q = 1 box minimiser and the stacked face enumeration
against the enumeration one face at a time, and reproducible model files."""

import numpy as np
import pytest

from lwlspi.improvement import _faces_2d, _faces_one_by_one, _faces_stacked, box_minimise


def test_one_dimensional_fast_path_equals_face_enumeration():
    rng = np.random.default_rng(3)
    n = 4000
    h = rng.normal(size=n) * rng.choice([1e-9, 1.0, 50.0], size=n)
    h[:200] = 0.0                                   # singular curvature
    c = rng.normal(size=n) * 5.0
    c[200:400] = -h[200:400] * rng.choice([-5.0, 5.0, 0.0], size=200)  # stationary point on a bound / at 0
    H, g = h[:, None, None], c[:, None]
    lo, hi = np.array([-5.0]), np.array([5.0])
    fast = box_minimise(H, g, lo, hi)
    slow = _faces_one_by_one(H, g, lo, hi, 1e-12 * (hi - lo))
    assert fast.tobytes() == slow.tobytes()
    assert np.all((fast >= lo) & (fast <= hi))


def _hard_quadratics(rng, n, Q):
    """Symmetric H (n, Q, Q) and g (n, Q) mixing definite, indefinite, singular and zero
    curvature, small integers (exact ties between faces), tiny and huge scales, and values whose
    q overflows (inf, NaN)."""
    A = rng.normal(size=(n, Q, Q))
    H = A + np.swapaxes(A, 1, 2)
    kind = rng.integers(0, 6, n)
    H[kind == 1] = np.einsum("nij,nkj->nik", A[kind == 1], A[kind == 1])  # positive semi-definite
    H[kind == 2] = 0.0
    H[kind == 3] = np.round(H[kind == 3])  # integers: ties
    v = rng.normal(size=(n, Q))
    H[kind == 4] = np.einsum("ni,nj->nij", v[kind == 4], v[kind == 4])  # rank one
    H *= rng.choice([1e-12, 1e-3, 1.0, 30.0, 1e300, 1e308], size=n)[:, None, None]
    g = rng.normal(size=(n, Q)) * rng.choice([0.0, 1.0, 7.0, 1e300], size=n)[:, None]
    g[kind == 3] = np.round(g[kind == 3])
    H = 0.5 * (H + np.swapaxes(H, 1, 2))
    H[kind == 5, 0, 0] = rng.choice([np.nan, np.inf, -np.inf])  # a diverged model's rows
    g[rng.random(n) < 0.02, -1] = np.nan
    return H, g


@pytest.mark.parametrize("Q", [1, 2, 3])
@pytest.mark.parametrize("n", [0, 1, 2, 5, 64, 200, 3001])
def test_stacked_faces_equal_the_faces_one_by_one(Q, n):
    """The stacked enumeration (a rollout's few rows) gives the bytes of one face at a time (a
    fit's many rows), signs of zero included, on every kind of quadratic and box, and box_minimise
    (which picks one by the number of rows) gives them too: a change of the reproduction's
    numbers would show here."""
    rng = np.random.default_rng(100 * Q + n)
    lo = -rng.uniform(0.5, 5.0, Q)
    hi = rng.uniform(0.5, 5.0, Q)
    lo[0] = 0.0  # a bound at zero: -0.0 and 0.0 candidates, and 0 * inf = NaN values of q
    with np.errstate(over="ignore", invalid="ignore"):
        H, g = _hard_quadratics(rng, n, Q)
        stacked = _faces_stacked(H, g, lo, hi, 1e-12 * (hi - lo))
        loop = _faces_one_by_one(H, g, lo, hi, 1e-12 * (hi - lo))
    assert stacked.shape == (n, Q)
    assert stacked.tobytes() == loop.tobytes()
    assert np.all((stacked >= lo) & (stacked <= hi))
    if Q > 1:  # Q = 1 takes the closed form (the test above), which keeps the faces of curvature
        # above about 1e154 that _solve_small's row norms overflow on, and may differ there, on
        # non-finite rows and in the sign of a zero command
        with np.errstate(over="ignore", invalid="ignore"):
            public = box_minimise(H, g, lo, hi)  # symmetrises H first: 1e308 entries overflow
            loop_of_symmetrised = _faces_one_by_one(0.5 * (H + np.swapaxes(H, 1, 2)), g, lo, hi,
                                                    1e-12 * (hi - lo))
        assert public.tobytes() == loop_of_symmetrised.tobytes()


@pytest.mark.parametrize("n", [1, 5, 64, 3001])
@pytest.mark.parametrize("box", ["plain", "zero_lower", "zero_upper", "negative_zero"])
def test_the_two_command_enumeration_on_columns_equals_the_faces_one_by_one(n, box):
    """Q = 2 (the doors' forces) on the columns of H and g gives the bytes of one face at a time:
    the same candidates, their zeros' signs included (a Cramer sum starts from einsum's +0.0, a
    clip of the interior takes the (n, 2) path), and the same ties, with bounds at 0 and -0 and
    zero, -0 and non-finite entries in H and g."""
    rng = np.random.default_rng(n + 7 * len(box))
    lo, hi = -rng.uniform(0.5, 5.0, 2), rng.uniform(0.5, 5.0, 2)
    if box == "zero_lower":
        lo[0] = 0.0
    elif box == "zero_upper":
        hi[1] = 0.0
    elif box == "negative_zero":
        lo[:] = -0.0
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        H, g = _hard_quadratics(rng, n, 2)
        H[rng.random(n) < 0.2] = -0.0
        g[rng.random(n) < 0.2] = -0.0
        g[rng.random(n) < 0.1] = 0.0
        columns = _faces_2d(H, g, lo, hi, 1e-12 * (hi - lo))
        loop = _faces_one_by_one(H, g, lo, hi, 1e-12 * (hi - lo))
    assert columns.shape == (n, 2) and columns.flags.c_contiguous
    assert columns.tobytes() == loop.tobytes()


def test_save_writes_the_same_bytes_for_the_same_fit(tmp_path):
    from lwlspi import LWLSPI

    rng = np.random.default_rng(0)
    y = rng.uniform(-1, 1, (400, 2))
    u = rng.uniform(-1, 1, (400, 1))
    y_next = y + 0.05 * np.column_stack([y[:, 1], u[:, 0]])
    j = (y**2).sum(axis=1) + 0.1 * u[:, 0] ** 2
    paths = []
    for name in ("a.npz", "b.npz"):
        model = LWLSPI(sigma2=0.5, w_min=0.1, gamma=0.9, max_iter=3).fit(y, u, y_next, j)
        model.save(tmp_path / name)
        paths.append(tmp_path / name)
    assert paths[0].read_bytes() == paths[1].read_bytes()
