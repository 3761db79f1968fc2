"""MAP inference over supporter, support type and structure class (thesis 3.1.1, after Silberman et al.).

Energy (eq. 3.2): sum_i -log D_s(f_su | S_i, T_i) - log D_m(f_st | M_i) + E_P(S, T, M), where
E_P penalises implausible class pairs (a prop holding up a wall, furniture on a prop, a floor
with a supporter). One supporter per region. Solved as a linear program (scipy HiGHS; the
LP relaxation of Silberman et al., or exactly as an integer program) over indicator
variables s (supporter, type), m (class) and their products w, tied to s and m by
marginalisation constraints.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import coo_matrix

from supportmap.datasets.errors import SupportMapError
from supportmap.datasets.types import StructureClass, SupportRelation, SupportType
from supportmap.inference.features import FLOOR
from supportmap.inference.hierarchical import NOT_RELATED, pair_probabilities
from supportmap.inference.regions import Region
from supportmap.inference.structure import CLASSES

FL, ST, FU, PR = range(4)
NONE = -1  # "no supporter": only the floor has none


def prior_energy(ci: int, cj: int, t: int, *, penalty: float = 6.0) -> float:
    """E_P of eq. 3.2 for region of class ci held by a region of class cj with type t (cj = -1: no supporter).

    penalty: an implausible pair costs as much as a support likelihood of e^-6 (Silberman et
    al. use hard constraints for the same pairs; a finite cost keeps the program feasible).
    """
    if cj == NONE:
        return 0.0 if ci == FL else penalty
    if ci == FL:
        return penalty
    if ci in (ST, FU):
        return 0.0 if (cj == FL and t == SupportType.BELOW) else penalty
    # props
    if cj == ST:
        return 0.0 if t == SupportType.SIDE else penalty
    if cj == FL and t != SupportType.BELOW:
        return penalty
    return 0.0


def map_support(regions: dict[int, Region], classes: dict[int, StructureClass], model: dict, *,
                class_prob: np.ndarray | None = None, max_candidates: int = 5,
                floor_present: bool | None = None,
                integral: bool = False) -> tuple[list[SupportRelation], dict[int, StructureClass]]:
    """MAP supporter, type and class of every region (Eq. 3.1: the argmin of the energy of eq. 3.2); returns
    relations (local ids) and classes.

    class_prob: P(M_i) rows in sorted-id order (CLASSES columns); one-hot of ``classes`` when None.
    max_candidates: supporters kept per region, the most probable by the support classifier.
    integral: solve the integer program exactly; by default the LP relaxation (as Silberman et
    al.), rounded per region to its largest supporter and class indicator.
    """
    ids = sorted(regions)
    n = len(ids)
    if n == 0:
        return [], {}
    pos = {r: k for k, r in enumerate(ids)}
    if class_prob is None:
        class_prob = np.full((n, 4), 1e-3)
        for r, c in classes.items():
            if r in pos:
                class_prob[pos[r], CLASSES.index(c)] = 1.0
        class_prob /= class_prob.sum(axis=1, keepdims=True)
    if floor_present is None:
        floor_present = any(classes.get(r) == StructureClass.FLOOR for r in ids)
    # support likelihoods for candidate pairs; the unseen floor is candidate 0 when no floor region
    options: list[tuple[int, int, int, float]] = []  # (region index, supporter id, type, cost)
    for i in ids:
        cands = [j for j in ids if j != i] + ([] if floor_present else [FLOOR])
        prob = pair_probabilities(regions, [(i, j) for j in cands], model)
        keep = list(np.argsort(prob[:, NOT_RELATED], kind="stable")[:max_candidates])
        keep += [k for k, j in enumerate(cands) if (j == FLOOR or classes.get(j) == StructureClass.FLOOR)
                 and k not in keep]  # the floor can always hold structure and furniture
        for k in keep:
            for t in (1, 2, 3):
                options.append((pos[i], cands[k], t, -np.log(max(prob[k, t], 1e-6))))
        options.append((pos[i], NONE, 0, 0.0))
    # variable layout: m (n*4), s (len(options)), w (per option: 4 x 4 class pairs, or 4 for fixed cj)
    n_m, n_s = 4 * n, len(options)
    cost = [-np.log(np.maximum(class_prob, 1e-6)).ravel(), np.array([o[3] for o in options])]
    rows, cols, vals, lo, hi = [], [], [], [], []
    w_cost = []
    var = n_m + n_s
    r = 0

    def add(row_entries, lb, ub):
        nonlocal r
        for c, v in row_entries:
            rows.append(r)
            cols.append(c)
            vals.append(v)
        lo.append(lb)
        hi.append(ub)
        r += 1

    for i in range(n):  # one class and one supporter option per region
        add([(4 * i + c, 1.0) for c in range(4)], 1, 1)
        add([(n_m + k, 1.0) for k, o in enumerate(options) if o[0] == i], 1, 1)
    for k, (i, j, t, _) in enumerate(options):
        fixed = None if (j not in pos) else pos[j]  # j = FLOOR or NONE: supporter class is fixed
        cj_range = range(4) if fixed is not None else [FL if j == FLOOR else NONE]
        wv = {}
        for ci in range(4):
            for cj in cj_range:
                wv[ci, cj] = var
                w_cost.append(prior_energy(ci, cj, t))
                var += 1
        add([(v, 1.0) for v in wv.values()] + [(n_m + k, -1.0)], 0, 0)  # sum w = s
        for ci in range(4):  # sum_cj w <= m_i,ci
            add([(wv[ci, cj], 1.0) for cj in cj_range] + [(4 * i + ci, -1.0)], -np.inf, 0)
        if fixed is not None:
            for cj in range(4):  # sum_ci w <= m_j,cj
                add([(wv[ci, cj], 1.0) for ci in range(4)] + [(4 * fixed + cj, -1.0)], -np.inf, 0)
    c = np.concatenate(cost + [np.array(w_cost)])
    a = coo_matrix((vals, (rows, cols)), shape=(r, var)).tocsr()
    integrality = np.zeros(var)
    integrality[: n_m + n_s] = 1 if integral else 0
    res = milp(c, constraints=LinearConstraint(a, lo, hi), integrality=integrality, bounds=Bounds(0, 1))
    if res.x is None:
        raise SupportMapError(f"MAP support program not solved: {res.message}")
    x = res.x
    m = x[:n_m].reshape(n, 4).argmax(axis=1)
    out_classes = {i: CLASSES[int(m[pos[i]])] for i in ids}
    relations = []
    s_val = x[n_m: n_m + n_s]
    owner = np.array([o[0] for o in options])
    for i in range(n):  # rounding: each region keeps its largest supporter indicator
        ks = np.flatnonzero(owner == i)
        k = int(ks[np.argmax(s_val[ks])])
        _, j, t, _ = options[k]
        if j != NONE:
            relations.append(SupportRelation(ids[i], int(j), SupportType(t)))
    return relations, out_classes
