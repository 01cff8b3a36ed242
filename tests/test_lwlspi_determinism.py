"""Bit-level determinism: the closed-form Q = 1 box minimiser, and reproducible model files."""

import numpy as np

from lwlspi.improvement import _box_minimise_faces, box_minimise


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
    slow = _box_minimise_faces(H, g, lo, hi, 1e-12 * (hi - lo))
    np.testing.assert_array_equal(fast, slow)
    assert np.all((fast >= lo) & (fast <= hi))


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
