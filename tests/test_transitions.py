"""Logged transition data: the in-memory form, the .npz format, the episode split and every refusal of bad input
(each one a row of docs/BAD_INPUT.md)."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
import torch

from sdeoc_torch.errors import SDEOCWarning, ValidationError
from sdeoc_torch.transitions import (
    LoggedDataWarning,
    TransitionData,
    TransitionDataset,
    check_box,
    check_enough,
    load_transitions,
    save_transitions,
)


def _arrays(N=50, n=2, m=1, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(N, n)), rng.normal(size=(N, m)), rng.normal(size=(N, n))


def _log(N=50, n=2, m=1, episodes=5, seed=0):
    x, u, y = _arrays(N, n, m, seed)
    return TransitionData(x, u, y, 0.01, np.repeat(np.arange(episodes), N // episodes))


# ---------------------------------------------------------------------------------------------- in-memory form
def test_fields_are_float64_tensors_with_the_given_values():
    x, u, y = _arrays(N=7, n=3, m=2)
    d = TransitionData(x, u, y, 0.05)
    assert (d.n, d.m, d.N, len(d), d.dt) == (3, 2, 7, 7, 0.05)
    assert d.x.dtype == d.u.dtype == d.y.dtype == torch.float64
    np.testing.assert_array_equal(d.x.numpy(), x)
    np.testing.assert_array_equal(d.u.numpy(), u)
    assert d.episode is None


def test_a_vector_input_is_one_input_column():
    x, u, y = _arrays(N=4, m=1)
    assert TransitionData(x, u[:, 0], y, 0.1).u.shape == (4, 1)


def test_from_trajectories_pairs_each_state_with_its_successor():
    rng = np.random.default_rng(1)
    states, inputs = rng.normal(size=(3, 6, 2)), rng.normal(size=(3, 5, 1))
    d = TransitionData.from_trajectories(states, inputs, 0.02)
    assert d.N == 15
    # row 5 + t of the flat log is step t of trajectory 1, by numpy indexing of the originals
    np.testing.assert_array_equal(d.x[7].numpy(), states[1, 2])
    np.testing.assert_array_equal(d.y[7].numpy(), states[1, 3])
    np.testing.assert_array_equal(d.u[7].numpy(), inputs[1, 2])
    assert d.episode.tolist() == [0] * 5 + [1] * 5 + [2] * 5


def test_split_keeps_whole_episodes_and_is_reproducible():
    d = _log(N=100, episodes=10)
    train, held = d.split(0.3, seed=4)
    assert train.N + held.N == 100 and held.N == 30
    assert not set(train.episode.tolist()) & set(held.episode.tolist())
    again = d.split(0.3, seed=4)[1]
    assert torch.equal(again.x, held.x)
    # the rows of an episode are its rows in the log
    e = int(held.episode[0])
    np.testing.assert_array_equal(held.x[held.episode == e].numpy(), d.x[d.episode == e].numpy())


def test_split_without_episodes_holds_out_contiguous_blocks():
    x, u, y = _arrays(N=200)
    d = TransitionData(x, u, y, 0.1)
    train, held = d.split(0.25, seed=0)
    assert held.N == 50 and train.N == 150  # 5 of 20 blocks of 10 rows
    rows = [int(np.flatnonzero((x == r).all(1))[0]) for r in held.x.numpy()]
    blocks = sorted({r // 10 for r in rows})
    assert len(blocks) == 5 and all(sum(1 for r in rows if r // 10 == b) == 10 for b in blocks)


def test_split_needs_two_episodes_and_a_share_in_0_1():
    d = _log(N=10, episodes=1)
    with pytest.raises(ValidationError, match="at least 2 episodes"):
        d.split(0.5, seed=0)
    with pytest.raises(ValidationError, match="held_out"):
        _log().split(1.0, seed=0)


def test_chunks_cover_the_rows_in_order():
    d = _log(N=23, episodes=1)
    parts = list(d.chunks(10))
    assert [p[0].shape[0] for p in parts] == [10, 10, 3]
    assert torch.equal(torch.cat([p[2] for p in parts]), d.y)
    with pytest.raises(ValidationError, match="size"):
        next(d.chunks(0))


def test_dataset_view_and_loader():
    d = _log(N=12, episodes=3)
    ds = d.as_dataset()
    assert isinstance(ds, TransitionDataset) and len(ds) == 12
    x, u, y = ds[3]
    assert torch.equal(x, d.x[3]) and torch.equal(u, d.u[3]) and torch.equal(y, d.y[3])
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=5)))
    assert torch.equal(batch[0], d.x[:5])


def test_to_device_keeps_values():
    d = _log()
    e = d.to("cpu")
    assert torch.equal(e.x, d.x) and e.dt == d.dt and torch.equal(e.episode, d.episode)


# --------------------------------------------------------------------------------------------------------- files
def test_save_and_load_round_trip(tmp_path):
    d = _log()
    save_transitions(tmp_path / "log.npz", d)
    e = load_transitions(tmp_path / "log.npz")
    assert torch.equal(e.x, d.x) and torch.equal(e.u, d.u) and torch.equal(e.y, d.y)
    assert e.dt == d.dt and torch.equal(e.episode, d.episode)


def test_load_trajectory_format(tmp_path):
    rng = np.random.default_rng(2)
    states, inputs = rng.normal(size=(4, 3, 1)), rng.normal(size=(4, 2, 1))
    np.savez(tmp_path / "t.npz", states=states, inputs=inputs, dt=0.1)
    d = load_transitions(tmp_path / "t.npz")
    assert d.N == 8 and d.episode.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    np.testing.assert_array_equal(d.y[:, 0].numpy(), states[:, 1:, 0].reshape(-1))


def _save(tmp_path, **arrays):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    return path


def test_nonfinite_rows_are_refused_with_the_first_row(tmp_path):
    x, u, y = _arrays(N=10)
    y[7, 1] = np.inf
    u[4, 0] = np.nan
    path = _save(tmp_path, x=x, u=u, y=y, dt=0.1)
    with pytest.raises(ValidationError, match=r"u in .* row 4 .*nonfinite='drop'"):
        load_transitions(path)
    with pytest.raises(ValidationError, match="row 4"):
        TransitionData(x, u, y, 0.1)


def test_nonfinite_rows_are_dropped_with_a_count(tmp_path):
    x, u, y = _arrays(N=10)
    y[7, 1] = np.inf
    u[4, 0] = np.nan
    path = _save(tmp_path, x=x, u=u, y=y, dt=0.1, episode=np.arange(10))
    with pytest.warns(LoggedDataWarning, match="dropped 2 of 10"):
        d = load_transitions(path, nonfinite="drop")
    keep = [i for i in range(10) if i not in (4, 7)]
    np.testing.assert_array_equal(d.x.numpy(), x[keep])
    assert d.episode.tolist() == keep
    with pytest.raises(ValidationError, match="nonfinite"):
        load_transitions(path, nonfinite="ignore")


def test_trajectories_cut_short_are_read_with_drop():
    states = np.arange(2 * 4 * 1, dtype=float).reshape(2, 4, 1)
    states[1, 2:] = np.nan  # the second trajectory ended after one step
    inputs = np.ones((2, 3, 1))
    with pytest.raises(ValidationError, match=r"y in the trajectories holds NaN or inf in row 4"):
        TransitionData.from_trajectories(states, inputs, 0.1)
    with pytest.warns(LoggedDataWarning, match="dropped 2 of 6"):
        d = TransitionData.from_trajectories(states, inputs, 0.1, nonfinite="drop")
    assert d.episode.tolist() == [0, 0, 0, 1] and d.y[-1].item() == states[1, 1, 0]


def test_all_rows_nonfinite_is_an_error(tmp_path):
    x, u, y = _arrays(N=3)
    x[:] = np.nan
    with pytest.raises(ValidationError, match="every transition"), warnings.catch_warnings():
        warnings.simplefilter("ignore", SDEOCWarning)
        load_transitions(_save(tmp_path, x=x, u=u, y=y, dt=0.1), nonfinite="drop")


def test_unequal_lengths_name_the_arrays(tmp_path):
    x, u, y = _arrays(N=10)
    with pytest.raises(ValidationError, match=r"'x': 10, 'u': 9, 'y': 10"):
        load_transitions(_save(tmp_path, x=x, u=u[:9], y=y, dt=0.1))
    with pytest.raises(ValidationError, match=r"'y': 8"):
        TransitionData(x, u, y[:8], 0.1)
    with pytest.raises(ValidationError, match=r"episode must have shape \(10,\)"):
        TransitionData(x, u, y, 0.1, np.arange(9))


def test_episode_ids_must_be_integers():
    x, u, y = _arrays(N=4)
    assert TransitionData(x, u, y, 0.1, np.array([0.0, 0.0, 1.0, 1.0])).episode.dtype == torch.int64
    with pytest.raises(ValidationError, match="non-integer values"):
        TransitionData(x, u, y, 0.1, np.array([0.0, 0.5, 1.0, 1.0]))
    with pytest.raises(ValidationError, match="integer ids"):
        TransitionData(x, u, y, 0.1, np.array([True, False, True, False]))


def test_input_columns_must_match_the_task(tmp_path):
    x, u, y = _arrays(N=10, m=2)
    with pytest.raises(ValidationError, match=r"u in .* has 2 columns, the task has m = 1"):
        load_transitions(_save(tmp_path, x=x, u=u, y=y, dt=0.1), m=1)


@pytest.mark.parametrize("dt", [None, 0.0, -0.1, np.nan, np.array([0.1, 0.2])])
def test_missing_or_nonpositive_dt(tmp_path, dt):
    x, u, y = _arrays(N=5)
    arrays = {"x": x, "u": u, "y": y} | ({} if dt is None else {"dt": dt})
    with pytest.raises(ValidationError, match="dt"):
        load_transitions(_save(tmp_path, **arrays))
    with pytest.raises(ValidationError, match="dt"):
        TransitionData(x, u, y, dt)  # type: ignore[arg-type]


def test_object_arrays_and_pickles_are_refused(tmp_path):
    x, u, y = _arrays(N=3)
    obj = np.empty(3, dtype=object)
    with pytest.raises(ValidationError, match="numeric arrays"):
        load_transitions(_save(tmp_path, x=obj, u=u, y=y, dt=0.1))
    path = tmp_path / "log.pkl"
    path.write_bytes(pickle.dumps({"x": x, "u": u, "y": y, "dt": 0.1}))
    with pytest.raises(ValidationError, match="numeric arrays"):
        load_transitions(path)
    with pytest.raises(ValidationError, match="numeric"):
        TransitionData(np.array([["a", "b"]]), u[:1], y[:1], 0.1)


def test_empty_files_and_zero_rows(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    with pytest.raises(ValidationError, match="is empty"):
        load_transitions(path)
    with pytest.raises(ValidationError, match="holds no arrays"):
        load_transitions(_save(tmp_path))
    with pytest.raises(ValidationError, match="zero rows"):
        load_transitions(_save(tmp_path, x=np.zeros((0, 2)), u=np.zeros((0, 1)), y=np.zeros((0, 2)), dt=0.1))
    with pytest.raises(ValidationError, match="does not exist"):
        load_transitions(tmp_path / "missing.npz")
    with pytest.raises(ValidationError, match="must hold x, u, y, dt"):
        load_transitions(_save(tmp_path, a=np.zeros(3), dt=0.1))


def test_states_outside_the_box_warn_with_the_share(tmp_path):
    x = np.linspace(-1.5, 1.5, 100)[:, None] * np.ones((1, 2))
    d = TransitionData(x, np.zeros((100, 1)), x, 0.1)
    share = float(np.mean((np.abs(x) > 1).any(1)))  # by numpy: 34 of 100 rows
    with pytest.warns(LoggedDataWarning, match=f"{100 * share:.1f}% of the logged states"):
        assert check_box(d, [[-1, 1], [-1, 1]]) == pytest.approx(share)
    save_transitions(tmp_path / "b.npz", d)
    with pytest.warns(LoggedDataWarning, match="outside the box"):
        load_transitions(tmp_path / "b.npz", box=[[-1, 1], [-1, 1]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_box(d, [[-1.4, 1.4], [-1.4, 1.4]]) < 0.1  # under 10%: silent
    with pytest.raises(ValidationError, match="n = 2"):
        check_box(d, [[-1, 1]])


def test_too_few_transitions_for_the_basis_name_n_and_k():
    d = _log(N=50, m=1)
    assert check_enough(d, 25) == 50  # (m + 1) K = 50 unknowns
    with pytest.raises(ValidationError, match=r"N = 50 .* K = 26"):
        check_enough(d, 26)
    with pytest.raises(ValidationError, match="N = 50"):
        check_enough(d, 5, minimum=100)
