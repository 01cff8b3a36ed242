"""The control-quality switches of issue 15 (docs/beyond.md, "Round 2"): `mirror`, a known
reflection symmetry that augments the data.

Off by default, a switch must leave Algorithm 1 and every cached result as they were: the
model file and the pipeline's fit key do not mention it."""

import json

import numpy as np
import pytest
from helpers import make_model, pendulum_data

from lwlspi import LWLSPI, DimensionError
from lwlspi.symmetry import check_mirror, mirror_transitions

PENDULUM_MIRROR = ([1.0, -1.0, -1.0], [-1.0])  # (cos q, sin q, qdot), tau


@pytest.fixture(scope="module")
def data():
    return pendulum_data(np.random.default_rng(3), obs="cos_sin")


def _header(path):
    with np.load(path, allow_pickle=False) as f:
        return json.loads(str(f["header"]))


def test_mirror_equals_a_fit_on_the_data_and_their_mirror_images(data):
    y, u, yn, j = data
    a = make_model(mirror=PENDULUM_MIRROR, obs_scale="std").fit(y, u, yn, j)
    sy, su = np.array(PENDULUM_MIRROR[0]), np.array(PENDULUM_MIRROR[1])
    b = make_model(obs_scale="std").fit(np.concatenate([y, y * sy]), np.concatenate([u, u * su]),
                                        np.concatenate([yn, yn * sy]), np.concatenate([j, j]))
    assert np.array_equal(a.centres_, b.centres_)
    assert np.array_equal(a.theta_, b.theta_)
    probe = y[::37]
    assert np.array_equal(a.policy(probe), b.policy(probe))


def test_mirror_makes_the_fitted_data_symmetric(data):
    # the standardisation of the augmented data is centred on the mirror plane: the mean of
    # every mirrored dimension is 0 (it is not on the raw babbling data)
    y, u, yn, j = data
    m = make_model(mirror=PENDULUM_MIRROR, obs_scale="std").fit(y, u, yn, j)
    assert np.allclose(m.obs_shift_[1:], 0.0, atol=1e-12)
    assert abs(m.obs_shift_[0] - y[:, 0].mean()) < 1e-12
    plain = make_model(obs_scale="std").fit(y, u, yn, j)
    assert np.abs(plain.obs_shift_[1:]).max() > 1e-6


def test_mirror_off_leaves_the_model_file_as_before(data, tmp_path):
    y, u, yn, j = data
    m = make_model().fit(y, u, yn, j)
    m.save(tmp_path / "m.npz")
    assert "mirror" not in _header(tmp_path / "m.npz")["params"]
    on = make_model(mirror=PENDULUM_MIRROR).fit(y, u, yn, j)
    on.save(tmp_path / "on.npz")
    assert _header(tmp_path / "on.npz")["params"]["mirror"] == [list(s) for s in PENDULUM_MIRROR]
    back = LWLSPI.load(tmp_path / "on.npz")
    assert np.array_equal(back.policy(y[:50]), on.policy(y[:50]))


def test_mirror_off_leaves_the_pipeline_fit_key_as_before():
    from pipeline import config
    from pipeline.params import model_params

    off = model_params(config.compose([]), 0.025)
    assert "mirror" not in off["switches"]
    on = model_params(config.compose(["+experiment=best_pendulum"]), 0.025)
    assert on["switches"]["mirror"] == [[1.0, -1.0, -1.0], [-1.0]]


@pytest.mark.parametrize("mirror, error, text", [
    (([1, -1], [-1]), DimensionError, "one sign per observation"),
    (([1, -1, 0.5], [-1]), ValueError, r"must be \+1 or -1"),
    (([1, 1, 1], [1]), ValueError, "identity"),
    ("yes", ValueError, "pair"),
])
def test_mirror_errors_name_the_problem_and_the_fix(data, mirror, error, text):
    y, u, yn, j = data
    with pytest.raises(error, match=text) as info:
        make_model(mirror=mirror).fit(y, u, yn, j)
    assert "mirror=(S_y, S_u)" in str(info.value)


def test_mirror_transitions_orders_originals_first():
    sy, su = check_mirror(([1, -1], [-1]), 2, 1)
    y = np.array([[1.0, 2.0]])
    out = mirror_transitions(y, np.array([[3.0]]), y + 1, np.array([0.5]), np.array([True]),
                             np.array([2.0]), sy, su)
    assert out[0].tolist() == [[1.0, 2.0], [1.0, -2.0]]
    assert out[1].tolist() == [[3.0], [-3.0]]
    assert out[2].tolist() == [[2.0, 3.0], [2.0, -3.0]]
    assert out[3].tolist() == [0.5, 0.5] and out[4].tolist() == [True, True]
    assert out[5].tolist() == [2.0, 2.0]
