"""The steps of fit compose as Algorithm 1: identities of the fit loop, its switches and its weights."""

import inspect
import warnings

import numpy as np
import pytest
from helpers import make_model, pendulum_data, weighted_transitions

from lwlspi import LWLSPI, quadratic_features

CONFIGS = {
    "default": {},
    "obs_scale=std": dict(obs_scale="std", sigma2=0.3),
    "evaluation=blended": dict(evaluation="blended", max_iter=12),
    "select_iterate=heldout": dict(select_iterate="heldout"),
    "select_iterate=train": dict(select_iterate="train"),
    "damping": dict(damping=0.5, max_iter=6),
    "raw weights, einsum": dict(normalise_weights=False, accumulation="einsum"),
    "clip, stop_on_cycle": dict(policy_improvement="clip", tol=0.3, max_iter=10, stop_on_cycle=True),
}


@pytest.fixture(scope="module")
def data():
    return weighted_transitions(7)


def fit(data, **kw):
    y, u, yn, j, terminal, weight = data
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_model(**kw).fit(y, u, yn, j, terminal=terminal, sample_weight=weight)


def fingerprint(m) -> bytes:
    """Every number a fit produces, as bytes (wall times excluded)."""
    parts = [m.theta_, m.centres_, m.obs_shift_, m.obs_scale_, np.array([m.n_iter_, m.selected_iteration_])]
    for h in m.history_:
        parts += [h["theta"], np.array([h["relative_change"], h["td_rms"], h["n_rank_deficient"],
                                        h.get("bellman_residual", 0.0)])]
    return b"".join(np.ascontiguousarray(p).tobytes() for p in parts) + repr(
        (m.converged_, m.cycle_, [h["cycle"] for h in m.history_])).encode()


@pytest.mark.parametrize("name", CONFIGS)
def test_the_same_fit_twice_gives_the_same_bytes(data, name):
    assert fingerprint(fit(data, **CONFIGS[name])) == fingerprint(fit(data, **CONFIGS[name]))


@pytest.mark.parametrize("name", ["default", "evaluation=blended", "damping", "raw weights, einsum"])
def test_a_shorter_fit_is_a_prefix_of_a_longer_one(data, name):
    kw = dict(CONFIGS[name], tol=0.0)
    short, long = fit(data, **dict(kw, max_iter=3)), fit(data, **dict(kw, max_iter=5))
    assert long.n_iter_ == 5
    for a, b in zip(short.history_, long.history_[:3], strict=True):
        assert a["theta"].tobytes() == b["theta"].tobytes()
        assert (a["relative_change"], a["td_rms"]) == (b["relative_change"], b["td_rms"])


@pytest.mark.parametrize("terminal_every", [0, 4])
def test_each_iterate_is_the_weighted_lstd_of_the_previous_greedy_policy(terminal_every):
    """theta_i solves (13)-(14) for pi_{i-1} = policy_at(i - 1), written out with numpy."""
    y, u, yn, j = pendulum_data(np.random.default_rng(5))
    live = np.ones(y.shape[0])
    if terminal_every:
        live[::terminal_every] = 0.0
    model = make_model(max_iter=4, tol=0.0, ridge=0.0, sigma2=1.0, w_min=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(y, u, yn, j, terminal=live == 0.0)
    Phi = quadratic_features(y, u)
    W = model.weights(y)  # hat w_k(y_n), (N, K)
    for i in range(1, model.n_iter_ + 1):
        Phi_next = quadratic_features(yn, model.policy_at(i - 1)(yn)) * live[:, None]
        theta = np.stack([np.linalg.solve(Phi.T @ (W[:, k, None] * (Phi - model.gamma * Phi_next)),
                                          Phi.T @ (W[:, k] * j)) for k in range(W.shape[1])])
        got = model.history_[i - 1]["theta"]
        # compare the Q-values they give on the data (theta itself is poorly scaled)
        np.testing.assert_allclose(Phi @ got.T, Phi @ theta.T, rtol=1e-6, atol=1e-6 * np.abs(Phi @ theta.T).max())


@pytest.mark.parametrize("damping", [0.0, 0.5])
def test_each_blended_sweep_regresses_on_the_blended_value_of_the_previous_policy(damping):
    """evaluation="blended": theta_i = (Phi^T W_k Phi)^-1 Phi^T W_k (j + gamma live q), where q_n is
    the blended model of the policy's previous theta (bar theta_{i-1}) at ybar_n and pi_{i-1}(ybar_n),
    written out with numpy. The fit keeps that successor value from the pass before when the
    policy's theta is the evaluated one (no damping), and computes it anew otherwise."""
    y, u, yn, j = pendulum_data(np.random.default_rng(5))
    live = np.ones(y.shape[0])
    live[::5] = 0.0
    model = make_model(evaluation="blended", damping=damping, max_iter=5, tol=0.0, ridge=0.0,
                       sigma2=1.0, w_min=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(y, u, yn, j, terminal=live == 0.0)
    Phi = quadratic_features(y, u)
    W, W_next = model.weights(y), model.weights(yn)
    for i in range(2, model.n_iter_ + 1):
        pol = model.history_[i - 2]["theta"]  # bar theta_{i-1}, whose greedy policy is pi_{i-1}
        Phi_next = quadratic_features(yn, model.policy_at(i - 1)(yn))
        q = np.einsum("nk,km,nm->n", W_next, pol, Phi_next)
        target = j + model.gamma * live * q
        theta = np.stack([np.linalg.solve(Phi.T @ (W[:, k, None] * Phi), Phi.T @ (W[:, k] * target))
                          for k in range(W.shape[1])])
        got = (model.history_[i - 1]["theta"] - damping * pol) / (1.0 - damping)  # the undamped theta_i
        np.testing.assert_allclose(Phi @ got.T, Phi @ theta.T, rtol=1e-6, atol=1e-6 * np.abs(Phi @ theta.T).max())


def test_per_dimension_sigma2_sets_each_dimension_s_width():
    """hat w_k(y) = exp(-sum_r (y_r - c_kr)^2 / (2 sigma2_r)) / sum_l (...): each width acts on its own axis."""
    rng = np.random.default_rng(2)
    y, u, yn, j = pendulum_data(rng)
    centres = y[::60]
    probe = rng.uniform(-2, 2, (50, 2))

    def weights(sigma2):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return make_model(sigma2=sigma2, centres=centres, max_iter=1).fit(y, u, yn, j).weights(probe)

    def by_hand(sigma2):
        a = np.exp(-0.5 * (((probe[:, None, :] - centres[None]) ** 2) / np.asarray(sigma2)).sum(-1))
        return a / a.sum(axis=1, keepdims=True)

    for sigma2 in ([0.3, 0.3], [0.3, 5.0], [5.0, 0.3]):
        np.testing.assert_allclose(weights(sigma2), by_hand(sigma2), rtol=1e-10, atol=1e-300)
    # widening the second axis only is not the same as widening both, nor as widening the first
    assert not np.allclose(weights([0.3, 5.0]), weights([0.3, 0.3]))
    assert not np.allclose(weights([0.3, 5.0]), weights([5.0, 0.3]))
    # along a line of constant y_2 through a centre, only sigma2_1 matters
    line = np.column_stack([np.linspace(-1, 1, 9) + centres[0, 0], np.full(9, centres[0, 1])])
    for s2 in ([0.3, 5.0], [0.3, 0.01]):
        d2 = ((line - centres[0]) ** 2 / np.asarray(s2)).sum(1)
        np.testing.assert_allclose(d2, (line[:, 0] - centres[0, 0]) ** 2 / 0.3, rtol=1e-12)


def test_allocation_uses_the_per_dimension_width():
    """A narrow axis needs more centres along it: the count grows as that axis's width shrinks."""
    y, u, yn, j = pendulum_data(np.random.default_rng(6))
    counts = []
    for sigma2 in ([0.5, 50.0], [0.5, 5.0], [0.5, 0.5]):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = make_model(sigma2=sigma2, w_min=0.1, max_iter=1).fit(y, u, yn, j)
        counts.append(m.centres_.shape[0])
        # every datum activates some centre above w_min under this per-dimension width
        d2 = ((y[:, None, :] - m.centres_[None]) ** 2 / np.asarray(sigma2)).sum(-1)
        assert np.all(np.exp(-0.5 * d2).max(axis=1) > 0.1 - 1e-12)
    assert counts[0] < counts[1] < counts[2]


BAD = {  # every keyword the estimator takes, with a value fit must refuse, and the message
    "sigma2": (-1.0, "sigma2 must be > 0"), "w_min": (2.0, "w_min must be in"),
    "gamma": (1.0, "gamma must be in"), "u_min": (9.0, "u_min must be < u_max"),
    "u_max": (-9.0, "u_min must be < u_max"), "max_iter": (0, "max_iter must be an integer"),
    "tol": (-1.0, "tol must be in"), "ridge": (-1.0, "ridge must be in"),
    "policy_improvement": ("x", "policy_improvement must be"),
    "initial_policy": (3, "initial_policy must be None"),
    "normalise_weights": ("yes", "normalise_weights must be True"),
    "min_weight": (-1.0, "min_weight must be in"), "singular": ("x", "singular must be"),
    "rcond": (0.0, "rcond must be in"), "centres": (np.zeros((2, 3)), r"centres must have shape \(K, 2\)"),
    "accumulation": ("x", "accumulation must be"), "stop_on_cycle": ("x", "stop_on_cycle must be True"),
    "damping": (1.0, "damping must be in"), "select_iterate": ("x", "select_iterate must be"),
    "holdout_fraction": (0.9, "holdout_fraction must be in"), "obs_scale": ("x", "obs_scale must be"),
    "evaluation": ("x", "evaluation must be"), "on_divergence": ("x", "on_divergence must be"),
    "max_memory": ("lots", "max_memory must be None, a number"), "n_jobs": (0, "n_jobs must be"),
    "mirror": ("x", "mirror must be None or a pair"),
    "spill_dir": ("/no/such/folder", "spill_dir must be 'auto', None or an existing folder"),
}


def test_every_keyword_is_stored_returned_and_validated_at_fit():
    """LWLSPI(**switches) as the pipeline builds it: each keyword is a parameter fit checks."""
    names = [p for p in inspect.signature(LWLSPI).parameters]
    assert set(names) >= set(BAD) and set(LWLSPI._PARAMS) == set(names)
    y, u, yn, j = pendulum_data(np.random.default_rng(0), n_episodes=1, n_steps=40)
    for name in names:
        value, message = BAD[name]
        m = LWLSPI(**{name: value})
        assert m.get_params()[name] is value  # the constructor only stores
        with pytest.raises(ValueError, match=message), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m.fit(y, u, yn, j)


def test_a_model_file_from_before_the_new_switches_loads(tmp_path, data):
    """Files written before on_divergence, max_memory, n_jobs and history_diverged existed."""
    import json

    m = fit(data, max_iter=3)
    m.save(tmp_path / "new.npz")
    with np.load(tmp_path / "new.npz") as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(str(arrays["header"]))
    for key in ("on_divergence", "max_memory"):  # (n_jobs is never saved)
        del header["params"][key]
    assert "n_jobs" not in header["params"]
    del header["history_diverged"]
    arrays["header"] = np.str_(json.dumps(header))
    np.savez(tmp_path / "old.npz", **arrays)
    old = LWLSPI.load(tmp_path / "old.npz")
    assert (old.on_divergence, old.max_memory, old.n_jobs) == ("fallback", "2GB", 1)
    np.testing.assert_array_equal(old.policy(data[0]), m.policy(data[0]))


@pytest.mark.parametrize("name", ["select_iterate=heldout", "select_iterate=train"])
def test_the_selection_scores_reuse_the_fits_weights_with_the_bytes_of_computing_them(data, name, monkeypatch):
    """The in-memory pass scores the iterates with its own hat w at y and at the successors;
    scoring with weights computed again from the rows (as a chunk of the chunked pass does)
    gives the same bytes: every number of the fit, the selected iterate and the scores."""
    import lwlspi.chunked as ch

    reused = fit(data, **CONFIGS[name])
    real = ch.ChunkKernel.bellman_squares
    calls = []

    def recompute(self, c, thetas, tables, weights=None):
        calls.append(weights is not None)
        return real(self, c, thetas, tables)

    monkeypatch.setattr(ch.ChunkKernel, "bellman_squares", recompute)
    recomputed = fit(data, **CONFIGS[name])
    assert calls == [True]
    assert fingerprint(reused) == fingerprint(recomputed)
    assert len({h["bellman_residual"] for h in reused.history_}) > 1
