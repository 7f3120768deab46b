"""The compiled SCP's rows (:mod:`~torchpromp.avoid.scp_compiled`): the tangent
half-spaces of every open problem at its iterate, in one compiled loop, as
:meth:`~torchpromp.avoid.scp_rows.SubproblemRows.solve_daqp` builds them (the sideways
normals of the first step where asked, the common normal between two overlapping
clearances, :mod:`~torchpromp.avoid.scp_overlap`)."""

from __future__ import annotations

import math

import numpy as np

from .compiled import compiled

__all__ = ["rows"]


@compiled
def _lateral(q_i, f_i, c_p, m, n_grid):  # pragma: no cover - compiled
    """Per obstacle one sideways normal ``(O, k)`` and whether it exists (see
    :meth:`~torchpromp.avoid.scp_rows.SubproblemRows._lateral_normals`)."""
    n_o, k = f_i.shape[0], c_p.shape[1]
    out = np.zeros((n_o, k))
    ok = np.zeros(n_o, dtype=np.bool_)
    for o in range(n_o):
        ti = 0
        for t in range(1, n_grid):
            if f_i[o, t] < f_i[o, ti]:
                ti = t
        ahead, behind = min(ti + 1, n_grid - 1), max(ti - 1, 0)
        tn, dn = 0.0, 0.0
        tan = np.empty(k)
        dvo = np.empty(k)
        for c in range(k):
            tan[c] = q_i[c, ahead] - q_i[c, behind]
            dvo[c] = q_i[c, ti] - c_p[o, c]
            tn += tan[c] * tan[c]
            dn += dvo[c] * dvo[c]
        tn = max(math.sqrt(tn), 1e-300)
        along = 0.0
        for c in range(k):
            tan[c] /= tn
            along += dvo[c] * tan[c]
        size = 0.0
        for c in range(k):
            dvo[c] -= along * tan[c]
            size += dvo[c] * dvo[c]
        size = math.sqrt(size)
        ok[o] = size > 1e-9 * max(math.sqrt(dn), 1e-300)
        for c in range(k):
            out[o, c] = m[c] * dvo[c] / max(size, 1e-300)
    return out, ok


@compiled
def _overlaps(q_i, f_i, c_p, dd_p, m):  # pragma: no cover - compiled
    """At points between two overlapping clearances, one normal for both rows (see
    :mod:`~torchpromp.avoid.scp_overlap`): per obstacle pair ``(a, b)``, ``a < b`` in
    order, the common normal ``(pairs, k)`` and where it applies ``(pairs, Ta)``, and
    whether any point lies inside two clearances at all."""
    n_o, ta = f_i.shape
    k = c_p.shape[1]
    n_pairs = n_o * (n_o - 1) // 2
    normal = np.zeros((n_pairs, k))
    between = np.zeros((n_pairs, ta), dtype=np.bool_)
    two = False
    for t in range(ta):
        inside = 0
        for o in range(n_o):
            if f_i[o, t] < dd_p[o]:
                inside += 1
        if inside >= 2:
            two = True
            break
    if not two:
        return normal, between, False
    tiny = np.finfo(np.float64).tiny
    line, e, da = np.empty(k), np.empty(k), np.empty(k)
    pair = 0
    for a in range(n_o):
        for b in range(a + 1, n_o):
            ll = 0.0
            for c in range(k):
                line[c] = c_p[b, c] - c_p[a, c]
                ll += line[c] * m[c] * line[c]
            e[:] = 0.0
            hit = False
            for t in range(ta):
                if not (f_i[a, t] < dd_p[a] and f_i[b, t] < dd_p[b]):
                    continue
                obtuse, along = 0.0, 0.0
                for c in range(k):
                    da[c] = q_i[c, t] - c_p[a, c]
                    obtuse += da[c] * m[c] * (da[c] - line[c])
                    along += da[c] * m[c] * line[c]
                if not obtuse < 0.0:
                    continue
                between[pair, t] = True
                hit = True
                along /= max(ll, tiny)
                for c in range(k):
                    e[c] += da[c] - along * line[c]
            if hit:
                ee = 0.0
                for c in range(k):
                    ee += e[c] * m[c] * e[c]
                if ee <= 1e-24 * ll:  # the stretch runs along the line: either side
                    j = 0
                    for c in range(1, k):
                        if abs(line[c]) * math.sqrt(m[c]) < abs(line[j]) * math.sqrt(m[j]):
                            j = c
                    for c in range(k):
                        e[c] = -(m[j] * line[j]) / max(ll, tiny) * line[c]
                    e[j] += 1.0
                    ee = 0.0
                    for c in range(k):
                        ee += e[c] * m[c] * e[c]
                if ee > 1e-24 * ll:
                    for c in range(k):
                        normal[pair, c] = m[c] * e[c] / math.sqrt(max(ee, tiny))
                else:  # no side with a length in the metric (a slab's zero weights)
                    between[pair, :] = False
            pair += 1
    return normal, between, True


@compiled
def rows(open_idx, pidx, u, q, f, act, lamw, obs, m, dd, amat, phi_t, ell, n_grid, margin,
          common, overlap):  # pragma: no cover - compiled
    """The subproblems' rows of the open problems, as
    :meth:`~torchpromp.avoid.scp_rows.SubproblemRows.solve_daqp` builds them: the
    tangent half-spaces ``g u >= h`` of the held rows at unit norm, problem after
    problem, with each row's cell ``t O + o`` and its last multiplier; the rows'
    counts and which problems a vanishing row left infeasible."""
    n_open = open_idx.shape[0]
    n, k, n_o = u.shape[1], m.shape[0], dd.shape[1]
    d, nf = amat.shape[2], phi_t.shape[0]
    n_maps = amat.shape[0]  # 1: shared, E: per problem, 0: none kept
    cnt = np.zeros(n_open, dtype=np.int64)
    for a in range(n_open):
        cnt[a] = act[open_idx[a]].sum()
    total = cnt.sum()
    g, h = np.empty((total, n)), np.empty(total)
    cell, lam0, size = np.empty(total, dtype=np.int64), np.empty(total), np.empty(total)
    dead = np.zeros(n_open, dtype=np.bool_)
    e = np.zeros(k)  # a normal where the path runs through a centre: any will do
    j_top = 0
    for c in range(k):
        if m[c] > m[j_top]:
            j_top = c
    e[j_top] = m[j_top] / math.sqrt(m[j_top])
    nv, row = np.empty(k), np.empty(n)
    lat, lat_ok = np.zeros((n_o, k)), np.zeros(n_o, dtype=np.bool_)
    ov, ov_at, ov_any = np.zeros((0, k)), np.zeros((0, 1), dtype=np.bool_), False
    pos = 0
    for a in range(n_open):
        i = open_idx[a]
        p = pidx[i]
        if common:
            lat, lat_ok = _lateral(q[i], f[i], obs[p], m, n_grid)
        elif overlap and n_o > 1 and k > 1:
            ov, ov_at, ov_any = _overlaps(q[i], f[i], obs[p], dd[p], m)
        start = pos
        big = 0.0
        for t in range(f.shape[2]):
            for o in range(n_o):
                if not act[i, o, t]:
                    continue
                fr = f[i, o, t]
                if common and lat_ok[o] and fr < dd[p, o]:
                    nv[:] = lat[o]
                elif fr < 1e-12:
                    nv[:] = e
                else:
                    for c in range(k):
                        nv[c] = m[c] * (q[i, c, t] - obs[p, o, c]) / fr
                if ov_any:  # between two overlapping clearances
                    pair = 0
                    for a_ in range(n_o):
                        for b_ in range(a_ + 1, n_o):
                            if (o == a_ or o == b_) and ov_at[pair, t]:
                                nv[:] = ov[pair]
                                fr = 0.0
                                for c in range(k):
                                    fr += nv[c] * (q[i, c, t] - obs[p, o, c])
                            pair += 1
                if n_maps:  # sum_j c_j phi_t^T L_j
                    ea = p if n_maps > 1 else 0
                    for c in range(n):
                        row[c] = nv[0] * amat[ea, t, 0, c]
                    for j in range(1, d):
                        for c in range(n):
                            row[c] += nv[j] * amat[ea, t, j, c]
                else:  # (c (x) phi_t)^T L, with problem p's own L
                    row[:] = 0.0
                    for j in range(d):
                        for b_ in range(nf):
                            wt = nv[j] * phi_t[b_, t]
                            for c in range(n):
                                row[c] += wt * ell[p, j * nf + b_, c]
                s2, gu = 0.0, 0.0
                for c in range(n):
                    s2 += row[c] * row[c]
                    gu += row[c] * u[i, c]
                nr = math.sqrt(s2)
                scale = 1.0 / nr if nr > 0.0 else 1.0
                for c in range(n):  # at unit norm (the vanishing ones are dropped below)
                    g[pos, c] = row[c] * scale
                h[pos] = (dd[p, o] * (1 + margin) - fr + gu) * scale
                size[pos] = nr
                big = max(big, nr)
                cell[pos] = t * n_o + o
                lam0[pos] = lamw[i, o, t]
                pos += 1
        # a vanishing row (the path cannot move there) is vacuous when met and proves
        # the subproblem infeasible when not
        w = start
        for r_ in range(start, pos):
            if size[r_] > 1e-12 * (1 + big):
                if w < r_:
                    g[w] = g[r_]
                    h[w], cell[w], lam0[w] = h[r_], cell[r_], lam0[r_]
                w += 1
            elif h[r_] > 0.0:
                dead[a] = True
        pos = start if dead[a] else w
        cnt[a] = pos - start
    return g[:pos], h[:pos], cnt, cell[:pos], lam0[:pos], dead
