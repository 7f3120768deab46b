"""Small linear-algebra helpers with one job each. Nothing here inverts a matrix."""

from __future__ import annotations

import contextlib

import torch
from torch import Tensor

__all__ = [
    "as_tensor_like",
    "batch_mv",
    "check_finite",
    "check_lower_cholesky",
    "check_psd",
    "check_symmetric",
    "gaussian_kl",
    "get_validate_args",
    "psd_repair",
    "robust_cholesky",
    "set_validate_args",
    "symmetrize",
]

# ------------------------------------------------------------------ validation
# Checks of the data (finite, PSD, times within the duration) are Python control flow
# on tensor values: they block torch.func.vmap and break torch.compile graphs. Like
# torch.distributions' validate_args, they can be switched off globally (this flag)
# or per object (ProMP(validate_args=...)); shape checks always run.
_VALIDATE_ARGS = True


def get_validate_args() -> bool:
    """The global default of value checks (see :class:`set_validate_args`)."""
    return _VALIDATE_ARGS


class set_validate_args:  # a class: also a context manager, like torch.set_grad_enabled
    """Switch the value checks of every entry point on or off, globally or in a block.

    ``tp.set_validate_args(False)`` switches them off until switched on again;
    ``with tp.set_validate_args(False): ...`` only inside the block (the previous
    setting is restored on exit). With the checks off, nothing inspects tensor
    values in Python: ``torch.func.vmap`` and ``torch.compile(fullgraph=True)`` work,
    and invalid inputs (NaN, times outside the duration, non-PSD covariances) give
    garbage instead of an error. A ProMP's own ``validate_args`` overrides this.
    """

    def __init__(self, value: bool) -> None:
        global _VALIDATE_ARGS
        if not isinstance(value, bool):
            raise TypeError(f"value must be a bool, got {type(value).__name__}")
        self.prev = _VALIDATE_ARGS
        _VALIDATE_ARGS = value

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> None:
        global _VALIDATE_ARGS
        _VALIDATE_ARGS = self.prev


def _resolve(validate: bool | None) -> bool:
    return _VALIDATE_ARGS if validate is None else validate


def as_tensor_like(x, ref: Tensor, name: str, validate: bool | None = None) -> Tensor:
    """Convert an input to the dtype and device of ``ref``, following torch's promotion.

    Python numbers, lists, integer and bool tensors and 0-dim float tensors are
    converted (torch does not let them raise the dtype either); a floating tensor (or
    NumPy array) of lower precision is promoted losslessly (float32 into a float64
    model). A lossy conversion (a float64 tensor into a float32 model, or complex) is
    refused with a TypeError: convert the model (``.double()``) or the input
    (``.float()``) explicitly. A tensor on another device is refused (a ValueError), as torch does.
    With validation on (``validate``, default: :func:`get_validate_args`) the values
    must be finite.
    """
    if not isinstance(x, Tensor):
        if hasattr(x, "dtype") and hasattr(x, "shape"):  # NumPy arrays keep their dtype
            x = torch.as_tensor(x, device=ref.device)
        else:  # Python numbers and nested lists are "weak": they take ref's dtype
            x = torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
    if x.device != ref.device:
        raise ValueError(f"{name} is on {x.device} but the model is on {ref.device}")
    if x.dtype != ref.dtype:
        # torch's rule: a 0-dim float tensor does not raise the dtype of a dimensioned
        # one (it converts like a Python number); a dimensioned one must be lossless
        if x.is_complex() or (x.is_floating_point() and x.ndim > 0
                              and torch.promote_types(x.dtype, ref.dtype) != ref.dtype):
            raise TypeError(f"{name} has dtype {x.dtype}, which does not convert losslessly to "
                            f"the model's {ref.dtype}: convert one of them explicitly "
                            f"(model.to({x.dtype}), or fit it with ProMP.fit(..., "
                            f"dtype={x.dtype}); or {name}.to({ref.dtype}))")
        x = x.to(ref.dtype)
    if _resolve(validate):
        check_finite(x, name)
    return x


def symmetrize(a: Tensor) -> Tensor:
    """``(a + a^T) / 2`` over the last two dims."""
    return 0.5 * (a + a.mT)


def batch_mv(a: Tensor, v: Tensor) -> Tensor:
    """Matrix-vector product ``(*b, m, n) x (*b, n) -> (*b, m)`` with broadcasting."""
    return (a @ v.unsqueeze(-1)).squeeze(-1)


def check_finite(x: Tensor, name: str) -> None:
    """Raise a ValueError naming ``name`` unless every value of ``x`` is finite."""
    # the sum is finite when every value is (a NaN or inf propagates): one reduction
    # instead of a bool tensor of x's size; only an overflowing sum needs the full check
    if x.numel() and bool(torch.isfinite(x.detach().sum())):
        return
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} must be finite (it contains NaN or inf)")


def _tol(a: Tensor) -> Tensor:
    scale = a.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min(1.0)
    return 1e3 * torch.finfo(a.dtype).eps * scale


def check_symmetric(a: Tensor, name: str) -> None:
    if a.ndim < 2 or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"{name} must be a square matrix (*batch, n, n), got {tuple(a.shape)}")
    err = (a - a.mT).abs().amax((-2, -1))
    if (err > _tol(a)).any():
        raise ValueError(f"{name} must be symmetric (max |A - A^T| = {err.max().item():.3g})")


def check_psd(a: Tensor, name: str) -> Tensor | None:
    """Raise unless ``a`` is symmetric positive semi-definite up to round-off.

    One ``cholesky_ex`` of the whole batch decides for the positive-definite elements;
    only those where it fails get an eigen-check (semi-definite ones pass, indefinite
    ones raise). Returns the Cholesky factor ``(*b, n, n)`` when every element
    factorised (callers keep it), else None.
    """
    check_finite(a, name)
    check_symmetric(a, name)
    # the factor of symmetrize(a), as robust_cholesky computes it (the same bits)
    chol, info = torch.linalg.cholesky_ex(symmetrize(a))
    failed = info > 0
    if not bool(failed.any()):
        return chol
    bad = a.detach()[failed] if a.ndim > 2 else a.detach()
    lo = torch.linalg.eigvalsh(symmetrize(bad)).amin(-1)
    if (lo < -_tol(bad) * a.shape[-1]).any():
        raise ValueError(
            f"{name} must be positive semi-definite (smallest eigenvalue {lo.min().item():.3g})"
        )
    return None


def check_lower_cholesky(a: Tensor, name: str) -> None:
    """Raise unless ``a (*b, n, n)`` is lower triangular with a positive diagonal (a
    Cholesky factor, as ``MultivariateNormal(scale_tril=...)`` takes)."""
    check_finite(a, name)
    x = a.detach()
    if bool(x.triu(1).any()):
        raise ValueError(f"{name} must be lower triangular (it has entries above the diagonal)")
    if bool((x.diagonal(dim1=-2, dim2=-1) <= 0).any()):
        raise ValueError(f"{name} must have a positive diagonal (a Cholesky factor)")


def robust_cholesky(a: Tensor, name: str = "covariance", jitter: float | None = None,
                    scale: Tensor | None = None, validate: bool | None = None) -> Tensor:
    """Cholesky factor of a PSD matrix ``(*b, n, n)``.

    Elements that are only semi-definite (a posterior after hard via-points is
    singular) get a relative diagonal jitter, growing tenfold until their
    factorisation succeeds (the others none); the jitter starts at ``jitter`` (default ``~1e3 eps``)
    times ``scale`` (default: the mean diagonal), so it is far below the scale of
    the matrix. Pass as ``scale`` the magnitude that the round-off in ``a`` is
    relative to when ``a`` is a difference (a posterior ``Sigma - V V^T`` pinned in
    every direction is all round-off of the prior's scale, its own diagonal is not).

    With validation off (``validate``, default :func:`get_validate_args`) it runs
    without data-dependent control flow (for ``vmap``/``torch.compile``): one
    factorisation and one retry at the first jitter level for the elements that
    failed; elements that fail both are NaN instead of an error.
    """
    a = symmetrize(a)
    chol, info = torch.linalg.cholesky_ex(a)
    checked = _resolve(validate)
    if checked and not bool((info > 0).any()):
        return chol
    eps = jitter if jitter is not None else 1e3 * torch.finfo(a.dtype).eps
    if scale is None:
        scale = a.diagonal(dim1=-2, dim2=-1).mean(-1)
    scale = torch.as_tensor(scale, dtype=a.dtype, device=a.device)
    scale = scale.abs().clamp_min(torch.finfo(a.dtype).tiny)
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    # only the elements that failed get jitter, each its own: a batched factor equals
    # the per-element one, whatever else is in the batch
    jit = torch.where(info > 0, eps * scale, torch.zeros_like(scale))
    if not checked:
        retry, info2 = torch.linalg.cholesky_ex(a + jit[..., None, None] * eye)
        out = torch.where((info > 0)[..., None, None], retry, chol)
        return torch.where((info2 > 0)[..., None, None], torch.nan, out)
    for _ in range(8):
        chol, info = torch.linalg.cholesky_ex(a + jit[..., None, None] * eye)
        failed = info > 0
        if not bool(failed.any()):
            return chol
        jit = torch.where(failed, 10.0 * jit, jit)
    raise ValueError(f"{name} is not positive semi-definite: Cholesky failed even with jitter")


def psd_repair(a: Tensor, floor: float = 0.0) -> tuple[Tensor, Tensor]:
    """Project symmetric matrices ``(*b, n, n)`` onto the PSD cone.

    Returns the repaired matrices and a bool mask ``(*b,)`` of those that needed it.
    Matrices whose Cholesky factorisation already succeeds are returned as they are;
    the others get their negative eigenvalues clipped to ``floor``.
    """
    a = symmetrize(a)
    # relative to the matrix's own scale (not clamped at 1 like _tol): a covariance of
    # scale 1e-12 with an eigenvalue of -2e-13 needs repair too
    scale = a.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min(torch.finfo(a.dtype).tiny)
    tol = 1e3 * torch.finfo(a.dtype).eps * scale
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    _, info = torch.linalg.cholesky_ex(a + tol[..., None, None] * eye)
    bad = info > 0
    if not bool(bad.any()):
        return a, bad
    out = a.clone()
    out[bad] = _PSDProjection.apply(a[bad], floor)
    return out, bad


class _PSDProjection(torch.autograd.Function):
    """``V max(Lambda, floor) V^T`` for symmetric ``a = V Lambda V^T``, with a gradient
    that stays finite for repeated eigenvalues.

    torch's generic ``eigh`` backward divides by eigenvalue gaps and gives NaN when
    two eigenvalues coincide (a prior pinned at several via-points has a repeated
    zero eigenvalue). The projection itself is smooth there; its derivative is the
    Daleckii-Krein formula ``dF = V (G o V^T dA V) V^T`` with the divided differences
    ``G_ij = (f(l_i) - f(l_j)) / (l_i - l_j)``, ``f'(l_i)`` where ``l_i = l_j``.
    """

    @staticmethod
    def forward(ctx, a: Tensor, floor: float) -> Tensor:
        evals, evecs = torch.linalg.eigh(a)
        ctx.save_for_backward(evals, evecs)
        ctx.floor = floor
        return symmetrize((evecs * evals.clamp_min(floor).unsqueeze(-2)) @ evecs.mT)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        evals, evecs = ctx.saved_tensors
        f = evals.clamp_min(ctx.floor)
        df = (evals > ctx.floor).to(evals.dtype)
        gap = evals.unsqueeze(-1) - evals.unsqueeze(-2)
        same = gap.abs() <= torch.finfo(evals.dtype).eps * evals.abs().amax(-1, keepdim=True
                                                                           ).unsqueeze(-1)
        divided = (f.unsqueeze(-1) - f.unsqueeze(-2)) / torch.where(same, 1.0, gap)
        g = torch.where(same, 0.5 * (df.unsqueeze(-1) + df.unsqueeze(-2)), divided)
        inner = evecs.mT @ symmetrize(grad) @ evecs
        return evecs @ (g * inner) @ evecs.mT, None


def gaussian_kl(mean_p: Tensor, chol_p: Tensor, mean_q: Tensor, chol_q: Tensor) -> Tensor:
    """``KL(N(mean_p, L_p L_p^T) || N(mean_q, L_q L_q^T))`` from Cholesky factors.

    Means ``(*b, k)``, factors ``(*b, k, k)`` (lower) -> ``(*b,)``. Uses triangular
    solves only: ``tr(S_q^-1 S_p) = ||L_q^-1 L_p||_F^2``.
    """
    k = mean_p.shape[-1]
    a = torch.linalg.solve_triangular(chol_q, chol_p, upper=False)
    b = torch.linalg.solve_triangular(chol_q, (mean_q - mean_p).unsqueeze(-1),
                                      upper=False).squeeze(-1)
    logdet_q = chol_q.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    logdet_p = chol_p.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return 0.5 * (a.square().sum((-2, -1)) + b.square().sum(-1) - k) + logdet_q - logdet_p


def version_key(tensors: tuple[Tensor | None, ...], keep_graph: bool = False) -> tuple | None:
    """What a factor cached from ``tensors`` depends on: the tensors (by identity) and
    their in-place version counters; None where nothing may be cached (under
    ``torch.compile``, ``vmap``, or when a tensor carries a graph).

    ``keep_graph``: a factor with a graph may be kept when no tensor is a leaf that
    requires grad (the tensors are outputs of a network, rebuilt every step, as
    ``MultivariateNormal`` keeps its ``scale_tril``); a leaf (an ``nn.Parameter``) is
    stepped in place between backward passes, and a kept graph would be stale.
    """
    if torch.compiler.is_compiling():
        return None
    if torch.is_grad_enabled() and any(
            x is not None and x.requires_grad and (x.is_leaf or not keep_graph)
            for x in tensors):
        return None
    try:
        return tuple((x, x._version, x.data_ptr()) if x is not None else None for x in tensors)
    except RuntimeError:  # functorch-wrapped tensors (vmap) have no storage
        return None


def same_version_key(a: tuple, b: tuple) -> bool:
    return all((x is None and y is None) or (x is not None and y is not None and x[0] is y[0]
                                             and x[1:] == y[1:]) for x, y in zip(a, b, strict=True))


@contextlib.contextmanager
def one_thread():
    """Run the block with one intra-op torch thread (restored afterwards): small tensor
    operations are faster so on a busy machine, and results do not depend on the
    machine's core count or OMP_NUM_THREADS."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def noise_matrix(x, d: int, ref: Tensor, name: str, validate: bool | None = None) -> Tensor:
    """An observation-noise argument as a ``(d, d)`` tensor like ``ref`` (a number
    ``s`` -> ``s I``)."""
    noise = as_tensor_like(x, ref, name, validate=validate)
    if noise.ndim == 0:
        noise = noise * torch.eye(d, dtype=ref.dtype, device=ref.device)
    if noise.shape != (d, d):
        raise ValueError(f"{name} must be a number or have shape ({d}, {d}), "
                         f"got {tuple(noise.shape)}")
    return noise
