"""LeRobot export/import: what lerobot itself reads back, and fits against known ProMPs.

Oracles: lerobot's own ``LeRobotDataset(repo_id, root=...)`` (opened offline), the
float32 cast of the inputs, the exact sample weights the trajectories were drawn
from, and a direct least-squares solve for the contextual map. The writer's own
format is checked in ``test_lerobot_export.py`` against lerobot's writer.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before lerobot / huggingface_hub load
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import torchpromp as tp
from torchpromp.io import lerobot as lio

pytest.importorskip("lerobot")
from lerobot.datasets.lerobot_dataset import LeRobotDataset

F64 = torch.float64
FPS = 20
N_T = 21  # frames: t = k / 20, k = 0..20, duration 1 s
N_EP = 40
REPO = "test/samples"


def _known_promp(n_dof: int = 2, n_basis: int = 6, seed: int = 0) -> tp.ProMP:
    g = torch.Generator().manual_seed(seed)
    basis = tp.GaussianBasis(n_basis)
    n = n_dof * n_basis
    mean = 0.5 * torch.randn(n, generator=g, dtype=F64)
    a = torch.randn(n, n, generator=g, dtype=F64)
    cov = 1e-3 * (a @ a.mT / n + 0.1 * torch.eye(n, dtype=F64))
    return tp.ProMP(mean, cov, basis, duration=1.0)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """N_EP samples of a known ProMP written as a LeRobot dataset."""
    promp = _known_promp()
    t = torch.arange(N_T, dtype=F64) / FPS
    g = torch.Generator().manual_seed(7)
    w = promp.rsample_weights((N_EP,), generator=g)  # (E, n)
    q = promp.trajectory(w, t=t)  # (E, T, d)
    qd = promp.trajectory(w, t=t, observe="velocity")
    env = torch.randn(N_EP, 3, generator=g, dtype=F64)
    root = tmp_path_factory.mktemp("lerobot") / "samples"
    episodes = (lio.Episode(q=q[i], qd=qd[i], t=t, env=env[i], task=f"task {i % 2}")
                for i in range(N_EP))
    count = lio.export_lerobot(root, episodes, FPS, repo_id=REPO,
                               env_names=["c0", "c1", "c2"])
    return dict(root=root, promp=promp, t=t, w=w, q=q, qd=qd, env=env, count=count)


def _columns(ds: LeRobotDataset, key: str) -> np.ndarray:
    """A feature column of the whole dataset as ``(N, c)`` float numpy, via datasets."""
    return np.stack([np.asarray(x) for x in ds.hf_dataset.with_format("numpy")[key]])


# --------------------------------------------------------------------- export
def test_export_loads_offline_with_one_episode_per_trajectory(exported):
    ds = LeRobotDataset(REPO, root=exported["root"])
    assert exported["count"] == N_EP
    assert ds.num_episodes == N_EP and ds.fps == FPS and len(ds) == N_EP * N_T
    assert list(ds.meta.episodes["length"]) == [N_T] * N_EP
    feats = ds.features
    assert tuple(feats["observation.state"]["shape"]) == (4,)
    assert feats["observation.state"]["dtype"] == "float32"
    assert tuple(feats["action"]["shape"]) == (2,)
    assert tuple(feats["observation.environment_state"]["shape"]) == (3,)
    assert feats["observation.environment_state"]["names"] == ["c0", "c1", "c2"]
    assert ds[N_T + 3]["task"] == "task 1"


def test_timestamps_are_exactly_k_over_fps(exported):
    ds = LeRobotDataset(REPO, root=exported["root"])
    ts = _columns(ds, "timestamp").reshape(N_EP, N_T)
    frames = _columns(ds, "frame_index").reshape(N_EP, N_T)
    k = np.arange(N_T)
    expected = (k / FPS).astype(np.float32)  # k / fps, stored as lerobot's float32
    assert (frames == k).all()
    assert (ts == expected).all()


def test_states_actions_and_env_equal_inputs_within_float32_rounding(exported):
    ds = LeRobotDataset(REPO, root=exported["root"])
    state = torch.from_numpy(_columns(ds, "observation.state")).reshape(N_EP, N_T, 4)
    action = torch.from_numpy(_columns(ds, "action")).reshape(N_EP, N_T, 2)
    env = torch.from_numpy(_columns(ds, "observation.environment_state")).reshape(N_EP, N_T, 3)
    q, qd = exported["q"], exported["qd"]
    # float32 is the stored type: the values are exactly the float32 roundings
    assert torch.equal(state, torch.cat([q, qd], -1).float())
    assert torch.equal(action[:, :-1], q[:, 1:].float())  # the next commanded position
    assert torch.equal(action[:, -1], q[:, -1].float())  # the last frame holds
    assert torch.equal(env, exported["env"].float()[:, None].expand(-1, N_T, -1))
    # and lerobot's own item access agrees
    item = ds[5 * N_T + 4]
    assert int(item["episode_index"]) == 5
    torch.testing.assert_close(item["observation.state"][:2], q[5, 4].float(), rtol=0, atol=0)


def test_interrupted_export_leaves_a_readable_dataset(tmp_path):
    """Episodes are written as they arrive, and finalize runs in a finally."""
    promp = _known_promp(seed=3)
    t = torch.arange(N_T, dtype=F64) / FPS
    q = promp.mean_trajectory(t)

    def episodes():
        for _ in range(3):
            yield {"q": q, "qd": torch.zeros_like(q)}
        raise RuntimeError("generation crashed")

    with pytest.raises(RuntimeError, match="crashed"):
        lio.export_lerobot(tmp_path / "ds", episodes(), FPS, repo_id=REPO)
    ds = LeRobotDataset(REPO, root=tmp_path / "ds")
    assert ds.num_episodes == 3 and len(ds) == 3 * N_T


def test_a_killed_writer_is_detected_and_a_finished_one_counted(tmp_path):
    import shutil

    t = torch.arange(5, dtype=F64) / 10
    q = torch.stack([t, -t], -1)
    w = lio.LeRobotWriter(tmp_path / "ds", 10, 2, repo_id=REPO)
    w.add_episode(t, q, q)
    # a copy taken before finalize is what a killed process leaves behind
    shutil.copytree(tmp_path / "ds", tmp_path / "killed")
    w.close()
    assert lio.count_episodes(tmp_path / "ds", REPO) == 1
    assert lio.count_episodes(tmp_path / "killed", REPO) is None
    assert lio.count_episodes(tmp_path / "nothing", REPO) is None


def test_merged_shards_keep_every_episode_in_order(tmp_path):
    t = torch.arange(4, dtype=F64) / 10
    roots = []
    for s, n in enumerate((2, 3)):
        roots.append(tmp_path / f"shard{s}")
        with lio.LeRobotWriter(roots[-1], 10, 2, env_dim=2, repo_id=REPO) as w:
            for i in range(n):
                q = torch.stack([t, -t], -1) + 10 * s + i
                w.add_episode(t, q, q, env=[float(10 * s + i), 0.0])
    assert lio.merge_lerobot(roots, tmp_path / "merged", REPO) == 5
    eps = lio.load_episodes(tmp_path / "merged", REPO, key="observation.environment_state")
    assert [float(y[0, 0]) for _, y in eps] == [0.0, 1.0, 10.0, 11.0, 12.0]
    assert LeRobotDataset(REPO, root=tmp_path / "merged").num_episodes == 5


@pytest.mark.parametrize("kwargs,match", [
    (dict(t=torch.linspace(0, 1, 5, dtype=F64)), r"k / fps"),
    (dict(q=torch.zeros(5, 3)), "q must have shape"),
    (dict(qd=torch.zeros(4, 2)), "qd must have the shape"),
    (dict(env=None), "env is required"),
    (dict(env=torch.zeros(3)), "env must have shape"),
    (dict(q=torch.full((5, 2), float("nan"))), "q must be finite"),
    (dict(task=""), "task"),
])
def test_writer_rejects_bad_episodes_naming_the_argument(tmp_path, kwargs, match):
    good = dict(t=torch.arange(5, dtype=F64) / 10, q=torch.zeros(5, 2), qd=torch.zeros(5, 2),
                env=torch.zeros(2), task="reach")
    with lio.LeRobotWriter(tmp_path / "ds", 10, 2, env_dim=2, repo_id=REPO) as w:
        with pytest.raises(ValueError, match=match):
            w.add_episode(**{**good, **kwargs})
        w.add_episode(**good)  # the writer is still usable afterwards
    assert LeRobotDataset(REPO, root=tmp_path / "ds").num_episodes == 1


def test_writer_refuses_bad_settings_and_non_empty_root(tmp_path):
    with pytest.raises(ValueError, match="fps"):
        lio.LeRobotWriter(tmp_path / "a", 20.0, 2)
    with pytest.raises(ValueError, match="env_dim"):
        lio.LeRobotWriter(tmp_path / "a", 20, 2, env_dim=1)
    with pytest.raises(ValueError, match="n_dof"):
        lio.LeRobotWriter(tmp_path / "a", 20, 1)
    assert not (tmp_path / "a").exists()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="not empty"):
        lio.LeRobotWriter(tmp_path / "b", 20, 2)


def test_writer_accepts_float32_time_grids_and_numpy(tmp_path):
    t = torch.arange(161, dtype=torch.float32) / 20  # rounded, but k / fps to float32
    q = np.stack([np.linspace(0, 1, 161), np.zeros(161)], -1)  # float64 numpy
    with lio.LeRobotWriter(tmp_path / "ds", 20, 2, repo_id=REPO) as w:
        w.add_episode(t, q, q)
    (ts, y), = lio.load_episodes(tmp_path / "ds", REPO, dofs=slice(0, 2))
    assert torch.equal(ts, (torch.arange(161, dtype=F64) / 20).float().double())
    torch.testing.assert_close(y, torch.from_numpy(q).float().double(), rtol=0, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_writer_accepts_cuda_float32_tensors(tmp_path):
    t = torch.arange(5, dtype=torch.float32, device="cuda") / 10
    q = torch.stack([t, 2 * t], -1)
    with lio.LeRobotWriter(tmp_path / "ds", 10, 2, repo_id=REPO) as w:
        w.add_episode(t, q, q)
    (_, y), = lio.load_episodes(tmp_path / "ds", REPO, dofs=slice(0, 2))
    torch.testing.assert_close(y, q.cpu().double(), rtol=0, atol=0)


# --------------------------------------------------------------------- import
def test_load_episodes_selects_key_and_dofs(exported):
    q, qd = exported["q"], exported["qd"]
    eps = lio.load_episodes(exported["root"], REPO, dofs=slice(2, 4))
    assert len(eps) == N_EP
    t, y = eps[11]
    assert t.dtype == F64 and y.shape == (N_T, 2)
    torch.testing.assert_close(y, qd[11].float().double(), rtol=0, atol=0)
    _, y = lio.load_episodes(exported["root"], REPO, dofs=[3, 0], episodes=[2, 5])[1]
    torch.testing.assert_close(y, torch.stack([qd[5, :, 1], q[5, :, 0]], -1).float().double(),
                               rtol=0, atol=0)
    with pytest.raises(KeyError, match=r"observation\.nope"):
        lio.load_episodes(exported["root"], REPO, key="observation.nope")
    with pytest.raises(ValueError, match="out of range"):
        lio.load_episodes(exported["root"], REPO, dofs=[7])


def test_loading_a_missing_dataset_fails_without_the_hub(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"meta/info\.json"):
        lio.load_episodes(tmp_path / "nothing", REPO)


def _page_flips(path) -> list[int]:
    """A byte offset in the middle of each column chunk of a parquet file (in one of its
    pages: dictionary or data, payload or header)."""
    import pyarrow.parquet as pq

    md = pq.ParquetFile(path).metadata
    out = []
    for g in range(md.num_row_groups):
        for c in range(md.num_columns):
            col = md.row_group(g).column(c)
            start = col.dictionary_page_offset or col.data_page_offset
            out.append(start + col.total_compressed_size // 2)
    return out


def test_a_flipped_bit_in_any_page_is_an_error_naming_the_file_never_other_numbers(
        exported, tmp_path):
    """The export writes a CRC in every parquet page and the readers check it: a bit
    flipped anywhere in a page gives the clean numbers or an error naming the dataset
    and the file. Oracle: the same flips read by pyarrow without the check, some of
    which return other numbers with no error."""
    import shutil

    import pyarrow.parquet as pq

    clean = lio.load_episodes(exported["root"], REPO, key="action")
    root = tmp_path / "ds"
    shutil.copytree(exported["root"], root)
    # every column of the data and the tasks, every 4th of the episodes' (stats) columns
    files = [(next(root.glob("data/*/*.parquet")), 1),
             (next(root.glob("meta/episodes/*/*.parquet")), 4),
             (root / "meta" / "tasks.parquet", 1)]
    silent = caught = 0
    for path, step in files:
        good = path.read_bytes()
        want = pq.read_table(path)
        for offset in _page_flips(path)[::step]:
            bad = bytearray(good)
            bad[offset] ^= 0x04
            path.write_bytes(bytes(bad))
            try:  # what a reader without page checksums gets
                other = not pq.read_table(path).equals(want)
            except (OSError, ValueError):
                other = False
            try:
                got = lio.load_episodes(root, REPO, key="action")
            except ValueError as exc:
                msg = str(exc)
                assert str(root) in msg and str(path.relative_to(root)) in msg, msg
                assert "\n" not in msg
                assert lio.count_episodes(root, REPO) is None
                caught += 1
            else:  # a flip that changes no value (e.g. a page header's statistics)
                assert not other, (path.name, offset)
                for (t0, y0), (t1, y1) in zip(clean, got, strict=True):
                    assert torch.equal(t0, t1) and torch.equal(y0, y1), (path.name, offset)
            silent += other
        path.write_bytes(good)
    assert silent > 0 and caught >= silent  # the check is what stopped the silent ones
    assert lio.load_episodes(root, REPO, key="action")[3][1].equal(clean[3][1])


def test_fitted_promp_reproduces_the_generating_mean(exported):
    promp, t, w = exported["promp"], exported["t"], exported["w"]
    # phase grid on the frames: no interpolation, so the fit sees the samples exactly
    fit = lio.fit_promp_from_lerobot(exported["root"], REPO, promp.basis, dofs=slice(0, 2))
    assert fit.n_dof == 2 and float(fit.duration) == pytest.approx(1.0, abs=1e-6)
    # exact oracle: the mean of the weights the samples were drawn with (the basis
    # reproduces them; the difference is float32 storage and the ridge term)
    torch.testing.assert_close(fit.mean, w.mean(0), rtol=0, atol=1e-4)
    # statistical oracle: within 5 standard errors of the true mean trajectory
    _, var = promp.marginals(t, noise=False)
    se = (var.diagonal(dim1=-2, dim2=-1) / N_EP).sqrt()
    err = (fit.mean_trajectory(t) - promp.mean_trajectory(t)).abs()
    assert bool((err <= 5 * se + 1e-5).all()), float((err / se).max())
    # and its covariance is the sample covariance of those weights (plus cov_reg)
    cov_ref = torch.cov(w.mT) + 1e-6 * torch.eye(w.shape[1], dtype=F64)
    torch.testing.assert_close(fit.cov, cov_ref, rtol=0, atol=2e-5)


def test_fit_puts_episodes_of_different_lengths_on_one_phase(tmp_path):
    """Episodes of the same smooth path at different durations and rates give the
    same ProMP mean in phase."""
    promp = _known_promp(n_dof=2, n_basis=5, seed=5)
    with lio.LeRobotWriter(tmp_path / "ds", 50, 2, repo_id=REPO) as w:
        for duration in (1.0, 1.6, 2.4):
            n = round(duration * 50) + 1
            z = torch.arange(n, dtype=F64) / 50 / duration
            q = promp.mean_trajectory(z)  # the same path, stretched in time
            w.add_episode(None, q, torch.zeros_like(q))
    fit = lio.fit_promp_from_lerobot(tmp_path / "ds", REPO, promp.basis, dofs=[0, 1])
    assert float(fit.duration) == pytest.approx((1.0 + 1.6 + 2.4) / 3, rel=1e-6)
    z = torch.linspace(0, 1, 41, dtype=F64)
    got = fit.mean_trajectory(z * fit.duration)
    torch.testing.assert_close(got, promp.mean_trajectory(z), rtol=0, atol=2e-3)


@given(lengths=st.lists(st.integers(2, 30), min_size=1, max_size=5),
       n_phase=st.integers(2, 50), slope=st.floats(-3, 3), offset=st.floats(-2, 2),
       seed=st.integers(0, 2**16))
def test_resampling_is_exact_for_paths_linear_in_time(lengths, n_phase, slope, offset, seed):
    """Linear interpolation reproduces a path linear in normalised time exactly, on
    irregular, unequal-length episodes packed into one flat array."""
    rng = np.random.default_rng(seed)
    ts, ys = [], []
    for n in lengths:
        u = np.sort(rng.uniform(0, 1, n))
        u[0], u[-1] = 0.0, 1.0
        u = np.maximum.accumulate(u + np.arange(n) * 1e-6)
        u = (u - u[0]) / (u[-1] - u[0])
        dur = rng.uniform(0.5, 3.0)
        ts.append(5.0 + dur * u)
        ys.append(np.stack([offset + slope * u, -slope * u], -1))
    lengths_a = np.array(lengths)
    starts = np.r_[0, np.cumsum(lengths_a)[:-1]]
    demos, dur = lio._resample(np.concatenate(ts), np.concatenate(ys), starts, lengths_a,
                               n_phase, F64)
    z = torch.linspace(0, 1, n_phase, dtype=F64)
    expected = torch.stack([offset + slope * z, -slope * z], -1).expand(len(lengths), -1, -1)
    torch.testing.assert_close(demos, expected, rtol=0, atol=1e-9)
    torch.testing.assert_close(dur, torch.tensor([t[-1] - t[0] for t in ts], dtype=F64))


def test_contextual_fit_recovers_a_linear_context_map(tmp_path):
    """Weights that depend linearly on a context stored in the environment state:
    the fitted map predicts what a direct least-squares solve predicts."""
    basis = tp.GaussianBasis(5)
    g = torch.Generator().manual_seed(11)
    n_ep, n = 30, 10
    c = torch.rand(n_ep, 2, generator=g, dtype=F64)  # contexts
    m0 = torch.randn(n, generator=g, dtype=F64)
    b = torch.randn(2, n, generator=g, dtype=F64)
    w = m0 + c @ b + 1e-3 * torch.randn(n_ep, n, generator=g, dtype=F64)
    t = torch.arange(N_T, dtype=F64) / FPS
    promp = tp.ProMP(m0, torch.eye(n, dtype=F64), basis, duration=1.0)
    q = promp.trajectory(w, t=t)
    env = torch.cat([torch.zeros(n_ep, 1, dtype=F64), c], -1)  # context in columns 1, 2
    lio.export_lerobot(tmp_path / "ds", (dict(q=q[i], qd=q[i], env=env[i]) for i in range(n_ep)),
                       FPS, repo_id=REPO)
    model = lio.fit_contextual_from_lerobot(tmp_path / "ds", REPO, basis, dofs=slice(0, 2),
                                            context_idx=[1, 2], degree=1, n_phase=N_T)
    c_new = torch.tensor([[0.2, 0.7], [0.9, 0.1]], dtype=F64)
    out = model(c_new)
    assert out.batch_shape == (2,)
    # direct least squares on the true weights, contexts as stored (float32)
    cf = c.float().double()
    f = torch.cat([torch.ones(n_ep, 1, dtype=F64), cf], -1)
    coef = torch.linalg.lstsq(f, w).solution
    ref = torch.cat([torch.ones(2, 1, dtype=F64), c_new], -1) @ coef
    torch.testing.assert_close(out.mean, ref, rtol=0, atol=2e-4)
    torch.testing.assert_close(out.mean, m0 + c_new @ b, rtol=0, atol=5e-3)
    # the residual covariance is the 1e-3 noise: its trace is close to n * 1e-6
    assert float(out.cov[0].trace()) == pytest.approx(n * 2e-6, rel=0.5)
    with pytest.raises(ValueError, match="context must have shape"):
        model(torch.zeros(3))


def test_fit_is_per_elbow_branch_and_refuses_to_average_them(tmp_path):
    """Episodes on two elbow branches (two postures far apart): ``branch=b`` fits that
    branch's episodes alone (the oracle: the same fit of a dataset holding only them),
    and without ``branch`` the mixed dataset is refused, naming both counts."""
    promp = _known_promp(n_dof=2, n_basis=5, seed=7)
    t = torch.arange(21, dtype=F64) / 20
    w = promp.rsample_weights((6,), generator=torch.Generator().manual_seed(3))
    q = promp.trajectory(w, t=t)  # (6, T, 2)
    branches = [0, 1, 1, 0, 1, 0]
    q = q + 3.0 * torch.tensor(branches, dtype=F64)[:, None, None]  # the mirrored posture
    swivel = torch.linspace(-1, 1, 21, dtype=F64)
    with lio.LeRobotWriter(tmp_path / "mixed", 20, 2, repo_id=REPO, branch=True,
                           swivel=True) as wr:
        for qi, b in zip(q, branches, strict=True):
            wr.add_episode(t, qi, torch.zeros_like(qi), branch=b, swivel=swivel)
    for b in (0, 1):
        with lio.LeRobotWriter(tmp_path / f"only{b}", 20, 2, repo_id=REPO) as wr:
            for qi, bi in zip(q, branches, strict=True):
                if bi == b:
                    wr.add_episode(t, qi, torch.zeros_like(qi))
    with pytest.raises(ValueError, match=r"both elbow branches .*branch 0: 3, branch 1: 3.*"
                                         r"pass branch=0 or branch=1"):
        lio.fit_promp_from_lerobot(tmp_path / "mixed", REPO, promp.basis, dofs=[0, 1])
    for b in (0, 1):
        got = lio.fit_promp_from_lerobot(tmp_path / "mixed", REPO, promp.basis, dofs=[0, 1],
                                         branch=b)
        ref = lio.fit_promp_from_lerobot(tmp_path / f"only{b}", REPO, promp.basis,
                                         dofs=[0, 1])
        torch.testing.assert_close(got.mean, ref.mean, rtol=0, atol=0)
        torch.testing.assert_close(got.cov, ref.cov, rtol=0, atol=0)
        assert float(got.mean_trajectory(t[:1])[0, 0] - promp.mean_trajectory(t[:1])[0, 0]) \
            == pytest.approx(3.0 * b, abs=0.5)
    # episodes of one branch only: no refusal without branch=
    one = lio.fit_promp_from_lerobot(tmp_path / "mixed", REPO, promp.basis, dofs=[0, 1],
                                     episodes=[0, 3, 5])
    torch.testing.assert_close(one.mean, lio.fit_promp_from_lerobot(
        tmp_path / "only0", REPO, promp.basis, dofs=[0, 1]).mean, rtol=0, atol=0)
    with pytest.raises(ValueError, match="branch must be 0"):
        lio.fit_promp_from_lerobot(tmp_path / "mixed", REPO, promp.basis, branch=2)
    with pytest.raises(ValueError, match=r"no 'observation\.branch' feature"):
        lio.fit_promp_from_lerobot(tmp_path / "only0", REPO, promp.basis, branch=0)
    # the features as LeRobotDataset loads them
    ds = LeRobotDataset(REPO, root=tmp_path / "mixed")
    assert ds.features[lio.BRANCH_KEY]["dtype"] == "int64"
    assert [int(ds[21 * i][lio.BRANCH_KEY]) for i in range(6)] == branches
    assert float(ds[5][lio.SWIVEL_KEY]) == pytest.approx(float(swivel[5]), abs=1e-7)
