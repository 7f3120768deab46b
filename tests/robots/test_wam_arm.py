"""tp.robots.wam7() is a Kinematics every task-space function takes; the mirrored
posture reaches the mirrored flange pose."""

import pytorch_kinematics as pk
import torch

import torchpromp as tp
from torchpromp.robots import Kinematics, wam7, wam7_chain, wam7_mirror_posture
from torchpromp.robots.taskspace import task_mean

F64 = torch.float64


def test_wam7_is_a_kinematics_the_task_space_functions_take():
    kin = wam7()
    assert isinstance(kin, Kinematics) and isinstance(kin.chain, pk.SerialChain)
    assert isinstance(wam7_chain(), pk.SerialChain)
    p = tp.ProMP(torch.zeros(7 * 5, dtype=F64), torch.eye(7 * 5, dtype=F64),
                 tp.GaussianBasis(5, dtype=F64))
    t = torch.linspace(0, 1, 4, dtype=F64)
    x = task_mean(p, kin, t)
    torch.testing.assert_close(x, kin.flange_position(torch.zeros(4, 7, dtype=F64)))
    # rewrapping shares the chain and takes new settings
    strict = Kinematics(kin, enforce_limits=True)
    assert strict.chain is kin.chain and strict.enforce_limits
    assert kin.get_joint_limits() == kin.chain.get_joint_limits()


def test_mirrored_posture_mirrors_the_flange_and_keeps_the_tool_axis():
    kin = wam7()
    q = torch.tensor([[-0.57, 1.768, 0.816, 2.505, -2.314, 1.327, 0.0],
                      [0.3, 1.2, -0.4, 1.8, 0.5, 0.9, 0.2]], dtype=F64)
    m = wam7_mirror_posture(q)
    assert bool(((m >= kin.lower) & (m <= kin.upper)).all())
    a, b = kin.flange_pose(q), kin.flange_pose(m)
    flip = torch.tensor([1.0, -1.0, 1.0], dtype=F64)
    torch.testing.assert_close(b[:, :3, 3], a[:, :3, 3] * flip, rtol=0, atol=1e-12)
    torch.testing.assert_close(b[:, :3, 2], a[:, :3, 2] * flip, rtol=0, atol=1e-12)
