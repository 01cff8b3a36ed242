"""Deep offline-RL peers through d3rlpy 2.8.1: TD3+BC, IQL and CQL on our transitions.

Thin wrappers, run on purpose in their own venv (``make peers-venv`` builds .venv-peers:
d3rlpy pins gymnasium==1.0.0, the lock has 1.4, and torch is several GB). d3rlpy and
torch are imported when a peer is trained, never at import time.

    from baselines.peers import train_peer
    result = train_peer("td3+bc", data, u_min, u_max, n_steps=20_000, eval_every=1_000,
                        evaluate=lambda policy: {"cost": ...}, seed=0)
    result.policy(y)      # (n, R) -> (n, Q), inside [u_min, u_max]
    result.curve          # [{"step", "train_seconds", **evaluate(policy)}, ...]

What is given to d3rlpy, and how (the only adaptations; nothing is tuned on our tasks):

- reward = -cost; ``terminated`` rows are d3rlpy terminals (no bootstrap), and the table
  is cut into episodes wherever ``truncated`` is set, the episode index changes, or a
  row's next observation is not the next row's observation. Each such run becomes one
  d3rlpy episode whose observations are the run's y followed by the last y_next (a final
  row with zero reward, flagged as a timeout), so d3rlpy's transitions are exactly ours:
  N in, N out, none dropped and none invented (``dataset_transitions`` says so).
- Commands are mapped affinely from [u_min, u_max] onto [-1, 1], the range of d3rlpy's
  tanh actors; the policy maps back and clips to the bounds.
- Hyper-parameters are those of d3rlpy's reproduction scripts for D4RL
  (reproductions/offline/td3_plus_bc.py, iql.py, cql.py), which follow the papers:
  * TD3+BC (Fujimoto & Gu 2021): lr 3e-4 (actor, critic), batch 256, target smoothing
    sigma 0.2 clipped at 0.5, alpha 2.5, actor update every 2 steps, standardised
    observations.
  * IQL (Kostrikov, Nair & Levine 2022): lr 3e-4, batch 256, expectile 0.7,
    temperature 3.0, weights capped at 100, rewards scaled by 1000 / (max - min
    episode return), actor lr cosine-annealed over the whole run (T_max = n_steps; the
    script's 500k is its n_steps).
  * CQL (Kumar et al. 2020): actor lr 1e-4, critic lr 3e-4, temperature lr 1e-4,
    alpha lr 3e-4 from alpha = e with threshold 10, conservative weight 5.0 (the
    script's value for datasets other than medium-v0), 10 action samples, batch 256,
    two hidden layers of 256.
  * gamma is d3rlpy's and the papers' 0.99 per step, unless ``gamma`` is given.
  ``overrides`` replaces any of these (d3rlpy Config keyword names).
- The budget is ``n_steps`` gradient steps (default 20k, against 0.5-1M in the papers);
  ``evaluate`` is called every ``eval_every`` steps on the current policy so that the
  learning curve shows whether the run flattened.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["PEERS", "PeerResult", "dataset_arrays", "peer_config", "train_peer"]

PEERS = ("td3+bc", "iql", "cql")


def _d3rlpy():
    try:
        import d3rlpy
    except ImportError as exc:
        raise ImportError("baselines.peers needs d3rlpy 2.8.1 and torch, which live in their own venv; "
                          "fix: make peers-venv, then run with .venv-peers/bin/python") from exc
    return d3rlpy


@dataclass
class PeerResult:
    """A trained peer: the policy, its learning curve and its cost.

    policy : callable (n, R) -> (n, Q), float64, inside [u_min, u_max]
    curve : list of dicts, one per evaluation: step, train_seconds (training time so far,
        evaluation excluded) and whatever ``evaluate`` returned
    train_seconds : float, total training time (evaluation excluded), model building and
        d3rlpy's setup included
    steps_per_second : float, gradient steps 2..n_steps over their training time (the
        setup and the first step, which builds the networks, left out)
    n_steps : int, gradient steps taken
    config : dict, the hyper-parameters given to d3rlpy (as in the Config, by name)
    dataset_transitions : int, transitions d3rlpy sees (equals the rows given)
    algo : the d3rlpy algorithm object (for saving or inspection)
    """

    policy: Callable[[np.ndarray], np.ndarray]
    curve: list[dict[str, Any]]
    train_seconds: float
    steps_per_second: float
    n_steps: int
    config: dict[str, Any]
    dataset_transitions: int
    algo: Any = field(repr=False, default=None)


# ---------------------------------------------------------------------------------------
# data: our transition table -> d3rlpy episodes
# ---------------------------------------------------------------------------------------


def _scale(u, u_min, u_max):
    """[u_min, u_max] -> [-1, 1], affine per dimension."""
    return 2.0 * (u - u_min) / (u_max - u_min) - 1.0


def _unscale(a, u_min, u_max):
    """[-1, 1] -> [u_min, u_max], then clipped to the box."""
    return np.clip(u_min + (np.asarray(a, dtype=float) + 1.0) * 0.5 * (u_max - u_min), u_min, u_max)


def dataset_arrays(data, u_min, u_max) -> dict[str, np.ndarray]:
    """The rows of a d3rlpy MDPDataset for a transition table (see the module docstring).

    data : sims.Transitions (observation, action, cost, next_observation, terminated,
        truncated, episode)
    Returns observations (M, R) float32, actions (M, Q) float32 in [-1, 1], rewards (M,)
    float32, terminals (M,), timeouts (M,), with M = N + the number of non-terminal runs.
    """
    y, u = np.asarray(data.observation, float), np.asarray(data.action, float)
    y_next, cost = np.asarray(data.next_observation, float), np.asarray(data.cost, float)
    term, trunc = np.asarray(data.terminated, bool), np.asarray(data.truncated, bool)
    episode = np.asarray(data.episode)
    N = y.shape[0]
    if N == 0:
        raise ValueError("the transition table is empty")
    # a run ends at row n if it terminates, is cut, or row n+1 does not continue it
    cont = np.zeros(N, bool)
    cont[:-1] = (episode[1:] == episode[:-1]) & np.all(y_next[:-1] == y[1:], axis=1)
    end = term | trunc | ~cont
    a = _scale(u, u_min, u_max)
    obs, act, rew, terminals, timeouts = [], [], [], [], []
    start = 0
    for stop in np.flatnonzero(end) + 1:
        rows = slice(start, stop)
        obs.append(y[rows])
        act.append(a[rows])
        rew.append(-cost[rows])
        t = np.zeros(stop - start)
        to = np.zeros(stop - start)
        if term[stop - 1]:
            t[-1] = 1.0  # terminal: d3rlpy does not bootstrap from the (zero) next state
            terminals.append(t)
            timeouts.append(to)
        else:
            terminals.append(np.append(t, 0.0))
            timeouts.append(np.append(to, 1.0))  # the final y_next row ends the episode
            obs.append(y_next[stop - 1 : stop])
            act.append(np.zeros((1, a.shape[1])))
            rew.append(np.zeros(1))
        start = stop
    return {"observations": np.concatenate(obs).astype(np.float32),
            "actions": np.concatenate(act).astype(np.float32),
            "rewards": np.concatenate(rew).astype(np.float32),
            "terminals": np.concatenate(terminals), "timeouts": np.concatenate(timeouts)}


def _quiet_d3rlpy():
    """d3rlpy logs through structlog at INFO and DEBUG on stdout: keep warnings only."""
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))


def _mdp_dataset(d3rlpy, arrays):
    return d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"], actions=arrays["actions"], rewards=arrays["rewards"],
        terminals=arrays["terminals"], timeouts=arrays["timeouts"],
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS)


# ---------------------------------------------------------------------------------------
# the algorithms, with their reproduction-script hyper-parameters
# ---------------------------------------------------------------------------------------


def peer_config(name: str, n_steps: int, gamma: float | None = None, overrides: dict | None = None):
    """The d3rlpy Config of a peer: (d3rlpy Config object, dict of the values set by us)."""
    d3rlpy = _d3rlpy()
    if name not in PEERS:
        raise ValueError(f"unknown peer {name!r}; expected one of {PEERS}")
    if name == "td3+bc":
        cls = d3rlpy.algos.TD3PlusBCConfig
        kw = dict(actor_learning_rate=3e-4, critic_learning_rate=3e-4, batch_size=256,
                  target_smoothing_sigma=0.2, target_smoothing_clip=0.5, alpha=2.5,
                  update_actor_interval=2,
                  observation_scaler=d3rlpy.preprocessing.StandardObservationScaler())
    elif name == "iql":
        cls = d3rlpy.algos.IQLConfig
        kw = dict(actor_learning_rate=3e-4, critic_learning_rate=3e-4,
                  actor_optim_factory=d3rlpy.optimizers.AdamFactory(
                      lr_scheduler_factory=d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=n_steps)),
                  batch_size=256, weight_temp=3.0, max_weight=100.0, expectile=0.7,
                  reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0))
    else:
        encoder = d3rlpy.models.encoders.VectorEncoderFactory([256, 256])
        cls = d3rlpy.algos.CQLConfig
        kw = dict(actor_learning_rate=1e-4, critic_learning_rate=3e-4, temp_learning_rate=1e-4,
                  alpha_learning_rate=3e-4, initial_alpha=float(np.e), actor_encoder_factory=encoder,
                  critic_encoder_factory=encoder, batch_size=256, n_action_samples=10,
                  alpha_threshold=10.0, conservative_weight=5.0)
    if gamma is not None:
        kw["gamma"] = float(gamma)
    kw.update(overrides or {})
    return cls(compile_graph=False, **kw), {k: (v if isinstance(v, (int, float, str, bool)) else repr(v))
                                           for k, v in kw.items()}


# ---------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------


def train_peer(name: str, data, u_min, u_max, *, n_steps: int = 20_000, eval_every: int = 1_000,
               evaluate: Callable[[Callable], dict] | None = None, seed: int = 0,
               gamma: float | None = None, n_threads: int | None = None,
               overrides: dict | None = None, quiet: bool = True) -> PeerResult:
    """Train one d3rlpy peer on a transition table and return its policy and learning curve.

    name : "td3+bc", "iql" or "cql"
    data : sims.Transitions (from sims.babble or pipeline.data.gym_adapter.babble_env)
    u_min, u_max : float or array of shape (Q,), the command bounds
    n_steps : gradient steps; eval_every : steps between evaluations (it divides n_steps)
    evaluate : callable policy -> dict of numbers (for example mean cost and t_up over the
        test starts), called after every ``eval_every`` steps; None: no curve
    seed : d3rlpy.seed(seed) (numpy, torch and random); n_threads : torch threads
    gamma, overrides : see the module docstring
    quiet : silence d3rlpy's per-epoch log lines (structlog, below WARNING) for this process
    """
    for key, value in (("n_steps", n_steps), ("eval_every", eval_every)):
        if not (isinstance(value, (int, np.integer)) and value >= 1):
            raise ValueError(f"{key} must be an integer >= 1, got {value!r}")
    if n_steps % eval_every:
        raise ValueError(f"eval_every must divide n_steps, got {eval_every} and {n_steps}")
    Q = np.asarray(data.action).shape[1]
    u_min = np.broadcast_to(np.asarray(u_min, float), (Q,)).copy()
    u_max = np.broadcast_to(np.asarray(u_max, float), (Q,)).copy()
    if not np.all(u_min < u_max):
        raise ValueError(f"u_min must be < u_max, got {u_min} and {u_max}")

    d3rlpy = _d3rlpy()
    import torch

    if n_threads is not None:
        torch.set_num_threads(int(n_threads))
    if quiet:
        _quiet_d3rlpy()
    d3rlpy.seed(int(seed))
    arrays = dataset_arrays(data, u_min, u_max)
    dataset = _mdp_dataset(d3rlpy, arrays)
    n_transitions = int(sum(ep.transition_count for ep in dataset.episodes))
    if n_transitions != len(data):
        raise RuntimeError(f"d3rlpy sees {n_transitions} transitions for {len(data)} rows: the episode "
                           "split in baselines.peers.dataset_arrays no longer matches d3rlpy's picker")
    config, recorded = peer_config(name, n_steps, gamma, overrides)
    algo = config.create(device="cpu:0")

    def policy(y):
        a = algo.predict(np.ascontiguousarray(np.asarray(y, dtype=np.float32)))
        return _unscale(np.asarray(a, dtype=float).reshape(len(a), Q), u_min, u_max)

    curve: list[dict[str, Any]] = []
    clock = {"train": 0.0, "since": time.perf_counter(), "first": 0.0}

    def callback(_algo, _epoch, total_step):
        if total_step == 1:
            clock["first"] = clock["train"] + time.perf_counter() - clock["since"]
        if evaluate is None or total_step % eval_every:
            return
        clock["train"] += time.perf_counter() - clock["since"]
        curve.append({"step": int(total_step), "train_seconds": clock["train"], **evaluate(policy)})
        clock["since"] = time.perf_counter()

    algo.fit(dataset, n_steps=n_steps, n_steps_per_epoch=eval_every, show_progress=False,
             logger_adapter=d3rlpy.logging.NoopAdapterFactory(), save_interval=n_steps + 1,
             callback=callback, experiment_name=f"{name}_{seed}", with_timestamp=False)
    clock["train"] += time.perf_counter() - clock["since"]
    rate = (n_steps - 1) / (clock["train"] - clock["first"]) if n_steps > 1 else float("nan")
    return PeerResult(policy=policy, curve=curve, train_seconds=clock["train"], steps_per_second=rate,
                      n_steps=n_steps,
                      config=recorded | {"name": name, "seed": int(seed)},
                      dataset_transitions=n_transitions, algo=algo)
