"""``torchpromp replay --plot`` draws each primitive in its own space: a lifted
recipe's plane primitive (metres) on the plane's axes, a joint-space primitive on the
joint axes, never one on the other's."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest
import torch
from matplotlib.collections import PolyCollection

import torchpromp as tp
from torchpromp.io import Recorder, read_recording
from torchpromp.jobs import replay

matplotlib.use("Agg")
F64 = torch.float64


def _promp(d: int, scale: float) -> tp.ProMP:
    basis = tp.GaussianBasis(4, dtype=F64)
    return tp.from_endpoints(torch.zeros(d, dtype=F64), scale * torch.ones(d, dtype=F64),
                             basis, prior_var=0.01 * scale)


@pytest.fixture()
def mixed(tmp_path):
    """A plane primitive (2-D, lifted: context plane_path, q 7 joints) and a joint-space
    primitive (7-D) in one recording."""
    plane, joints = _promp(2, 0.4), _promp(7, 2.0)
    t = torch.linspace(0, 1, 11, dtype=F64)
    g = torch.Generator().manual_seed(0)
    with Recorder(tmp_path / "r.mcap") as rec:
        p_id, j_id = rec.add_primitive(plane, "plane"), rec.add_primitive(joints, "joints")
        for _ in range(3):
            path = plane.sample(t=t, generator=g)  # (T, 2) metres
            q = torch.randn(11, 7, generator=g, dtype=F64)
            rec.write_trajectory(t, q, q, primitive=p_id, context={"plane_path": path},
                                 obstacles=torch.tensor([[0.2, 0.1]], dtype=F64),
                                 obstacle_radii=torch.tensor([0.03], dtype=F64))
            q = joints.sample(t=t, generator=g)
            rec.write_trajectory(t, q, q, primitive=j_id)
    return read_recording(tmp_path / "r.mcap"), plane, joints, p_id, j_id


def _band_range(p: tp.ProMP, j: int) -> tuple[float, float]:
    t = torch.linspace(0, float(p.duration), 200, dtype=F64)
    m, s = p.mean_trajectory(t)[:, j], p.variance_trajectory(t)[:, j].sqrt()
    return float((m - 2 * s).min()), float((m + 2 * s).max())


def test_each_band_is_drawn_on_the_axes_of_its_own_space(mixed):
    rec, plane, joints, p_id, j_id = mixed
    assert replay._spaces(rec) == {p_id: "plane", j_id: "joints"}
    fig = replay.recording_figure(rec)
    try:
        by_title = {ax.get_title(): ax for ax in fig.axes if ax.get_title()}
        for j in range(7):
            ax = by_title[f"joint {j + 1}"]
            bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
            assert len(bands) == 1, ax.get_title()  # the joint primitive's only
            ys = bands[0].get_paths()[0].vertices[:, 1]
            assert (ys.min(), ys.max()) == pytest.approx(_band_range(joints, j), abs=1e-9)
            assert ax.get_ylabel() in ("q [rad]", "")
        for k, name in enumerate("xy"):
            ax = by_title[f"plane primitive, axis {name}"]
            bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
            assert len(bands) == 1
            ys = bands[0].get_paths()[0].vertices[:, 1]
            assert (ys.min(), ys.max()) == pytest.approx(_band_range(plane, k), abs=1e-9)
            assert ax.get_ylabel() == f"{name} [m]"
            # the plane paths, not the joints, are what is plotted there
            lines = [np.asarray(ln.get_ydata()) for ln in ax.lines]
            paths = [r.context["plane_path"][:, k].numpy() for r in rec.trajectories
                     if "plane_path" in r.context]
            assert all(any(np.array_equal(p, y) for y in lines) for p in paths)
        assert "plane from above (obstacles of the first 8)" in by_title
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_a_joint_only_recording_has_no_plane_panels(tmp_path):
    joints = _promp(3, 1.0)
    t = torch.linspace(0, 1, 5, dtype=F64)
    with Recorder(tmp_path / "j.mcap") as rec:
        pid = rec.add_primitive(joints)
        q = joints.mean_trajectory(t)
        rec.write_trajectory(t, q, q, primitive=pid)
    fig = replay.recording_figure(read_recording(tmp_path / "j.mcap"))
    try:
        titles = [ax.get_title() for ax in fig.axes]
        assert not any(tt.startswith("plane") for tt in titles)
        assert sum(tt.startswith("DoF") for tt in titles) == 3
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
    png = tmp_path / "j.png"
    replay.plot_recording(read_recording(tmp_path / "j.mcap"), png)
    assert png.read_bytes()[:4] == b"\x89PNG"
