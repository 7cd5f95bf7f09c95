"""Fast exact landmark Jacobians: pose (sparse in joints) and shape (analytic in beta).

``SparseLandmarkJacobian`` returns exactly what ``jacobians.LandmarkJacobian`` returns (same
parameterisation: a world-frame rotation increment per joint about its posed position, applied to
its subtree, then translation) but exploits the structure of skinning:

* a joint that carries *every* point a marker depends on (its vertex, offset and the one-ring that
  defines its normal) moves the whole marker rigidly: the column block is ``-[x - c_j]x``, as for
  a joint landmark on its ancestors. These "rigid" joints are the marker's ancestor chain;
* joints that influence none of those points give zero;
* only the few joints that carry *part* of the ring (typically the one or two joints nearest the
  marker) need the full lever / normal-derivative computation, done for those (marker, joint)
  pairs alone.

The normal derivative uses ``d(e1 x e2) = [dL1 e2^T - dL2 e1^T + (e1.dL2 - dL1.e2) I] omega`` per
face, with ``dL`` the lever differences of the face's edges.

``ShapeJacobian`` is d landmarks / d beta at fixed local rotations: posed points are linear in the
shaped rest points and rest joints; only the normals are not, and they are differentiated through
the one-ring's faces like the pose Jacobian.

As in ``LandmarkJacobian``, pose correctives (posedirs) are not differentiated.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from ..layouts.landmarks import LandmarkResult, LayoutLandmarks
from ..rotations import skew
from .jacobians import subtree_matrix

# A point whose skinning weights inside a subtree sum to 1 within this is carried rigidly by it
# (body weights are stored as float32: row sums are 1 to ~1e-7).
FULL_MASS_TOLERANCE = 1e-6


class SparseLandmarkJacobian:
    """Drop-in for ``LandmarkJacobian``: ``(result, betas) -> (B, L, 3, 3J + 3)``."""

    def __init__(self, landmarks: LayoutLandmarks):
        self.landmarks = lm = landmarks
        body = lm.body
        num_joints = body.num_joints
        self.num_params = 3 * num_joints + 3
        sub = subtree_matrix(body.parents)  # sub[j, k]: k is j or below j
        faces = lm.support_faces
        num_support = len(lm.support_vertices)
        num_markers = len(lm.marker_vertices)
        self.incidence = lm.marker_faces  # (M, F)

        # Points: support vertices, then marker base points (vertex + offset, the vertex's weights).
        point_weights = np.concatenate([body.weights[lm.support_vertices], body.weights[lm.marker_vertices]])
        mass = point_weights @ sub.T.astype(np.float64)  # (P, J): weight carried by sub(j)

        full = np.zeros((num_markers, num_joints), dtype=bool)
        partial = np.zeros((num_markers, num_joints), dtype=bool)
        for m in range(num_markers):
            ring = np.unique(faces[self.incidence[m]])
            masses = np.concatenate([mass[ring], mass[num_support + m][None]])
            full[m] = (np.abs(masses - 1.0) < FULL_MASS_TOLERANCE).all(0)
            partial[m] = (masses > FULL_MASS_TOLERANCE).any(0) & ~full[m]
        rigid = np.concatenate([full, sub.T[lm.joint_ids]], axis=0)  # (L, J): joints ride on ancestors
        self.rigid = rigid
        self.rigid_landmark, self.rigid_joint = np.nonzero(rigid)
        self.pair_marker, self.pair_joint = np.nonzero(partial)
        num_pairs = len(self.pair_marker)

        # Levers L_{q,j} = sum_{k in sub(j)} w_qk (P_qk - c_j) are needed for each pair's base point
        # and for the vertices of each pair's ring faces: the "combos" (point, joint).
        combo_index: dict[tuple[int, int], int] = {}

        def combo(point: int, joint: int) -> int:
            return combo_index.setdefault((point, joint), len(combo_index))

        self.pair_base = np.array([combo(num_support + m, j) for m, j in zip(self.pair_marker, self.pair_joint)],
                                  dtype=np.int64)
        pf_pair, pf_face, pf_c0, pf_c1, pf_c2 = [], [], [], [], []
        for p, (m, j) in enumerate(zip(self.pair_marker, self.pair_joint)):
            for f in np.flatnonzero(self.incidence[m]):
                v0, v1, v2 = faces[f]
                pf_pair.append(p)
                pf_face.append(f)
                pf_c0.append(combo(int(v0), int(j)))
                pf_c1.append(combo(int(v1), int(j)))
                pf_c2.append(combo(int(v2), int(j)))
        self.pf_face = np.array(pf_face, dtype=np.int64)
        self.pf_c0, self.pf_c1, self.pf_c2 = (np.array(c, dtype=np.int64) for c in (pf_c0, pf_c1, pf_c2))
        self.pf_sum = sparse.csr_matrix((np.ones(len(pf_pair)), (np.array(pf_pair, dtype=np.int64), np.arange(len(pf_pair)))),
                                        shape=(num_pairs, len(pf_pair)))
        combos = sorted(combo_index.items(), key=lambda item: item[1])
        self.combo_point = np.array([c[0][0] for c in combos], dtype=np.int64)
        self.combo_joint = np.array([c[0][1] for c in combos], dtype=np.int64)
        self.combo_mass = mass[self.combo_point, self.combo_joint] if combos else np.zeros(0)
        # Terms of each combo: joints k in sub(j) with w_qk > 0.
        rows, term_point, term_joint, term_weight = [], [], [], []
        for c, (q, j) in enumerate(zip(self.combo_point, self.combo_joint)):
            for k in np.flatnonzero((point_weights[q] > 0) & sub[j]):
                rows.append(c)
                term_point.append(q)
                term_joint.append(k)
                term_weight.append(point_weights[q, k])
        self.term_point = np.array(term_point, dtype=np.int64)
        self.term_joint = np.array(term_joint, dtype=np.int64)
        self.term_sum = sparse.csr_matrix((np.array(term_weight, dtype=np.float64),
                                           (np.array(rows, dtype=np.int64), np.arange(len(rows)))),
                                          shape=(len(combos), len(rows)))
        self.num_support = num_support
        self._cache = None
        self._build_normal_equations(sub)

    def _term_rest_points(self, betas) -> np.ndarray:
        """(1 or B, T, 3) rest positions of the lever terms' points (cached for the last shape)."""
        key = None if betas is None else np.asarray(betas, dtype=np.float64).reshape(np.shape(betas)[0] if np.ndim(betas) == 2 else 1, -1)
        if self._cache is not None and ((key is None and self._cache[0] is None) or (
                key is not None and self._cache[0] is not None and key.shape == self._cache[0].shape
                and np.array_equal(key, self._cache[0]))):
            return self._cache[1]
        lm = self.landmarks
        body = lm.body
        support = body.shaped_vertices(key, lm.support_vertices)
        markers = body.shaped_vertices(key, lm.marker_vertices) + lm.offsets[None]
        points = np.concatenate([support, markers], axis=1)[:, self.term_point]
        self._cache = (None if key is None else key.copy(), points)
        return points

    def __call__(self, result: LandmarkResult, betas=None) -> np.ndarray:
        lm = self.landmarks
        out = result.body
        batch, num_joints = out.joints.shape[:2]
        num_landmarks = result.landmarks.shape[1]
        jac = np.zeros((batch, num_landmarks, 3, num_joints + 1, 3))
        jac[:, :, :, num_joints, :] = np.eye(3)

        lever = result.landmarks[:, self.rigid_landmark] - out.joints[:, self.rigid_joint]  # (B, R, 3)
        jac[:, self.rigid_landmark, :, self.rigid_joint, :] = -np.swapaxes(skew(lever), 0, 1)

        if len(self.pair_marker):
            jac[:, self.pair_marker, :, self.pair_joint, :] = np.swapaxes(self._partial_blocks(result, betas), 0, 1)
        return jac.reshape(batch, num_landmarks, 3, self.num_params)

    def _partial_blocks(self, result: LandmarkResult, betas) -> np.ndarray:
        """(B, P, 3, 3) exact blocks for the (marker, joint) pairs with partial influence."""
        lm = self.landmarks
        out = result.body
        batch = out.joints.shape[0]
        rest = self._term_rest_points(betas)  # (1 or B, T, 3)
        skin = out.skinning[:, self.term_joint]  # (B, T, 3, 4)
        if rest.shape[0] == 1:
            carried = np.einsum("btrc,tc->btr", skin[..., :3], rest[0]) + skin[..., 3]
        else:
            carried = np.einsum("btrc,btc->btr", skin[..., :3], rest) + skin[..., 3]
        q = (self.term_sum @ carried.transpose(1, 0, 2).reshape(len(self.term_point), -1)).reshape(-1, batch, 3)
        levers = q.transpose(1, 0, 2) - self.combo_mass[None, :, None] * out.joints[:, self.combo_joint]  # (B, C, 3)

        posed = out.vertices
        faces = lm.support_faces
        e1_all = posed[:, faces[:, 1]] - posed[:, faces[:, 0]]
        e2_all = posed[:, faces[:, 2]] - posed[:, faces[:, 0]]
        normal = lm.sum_over_marker_faces(np.cross(e1_all, e2_all))  # (B, M, 3)
        length = np.linalg.norm(normal, axis=-1)
        unit = normal / length[..., None]

        e1, e2 = e1_all[:, self.pf_face], e2_all[:, self.pf_face]  # (B, PF, 3)
        d1 = levers[:, self.pf_c1] - levers[:, self.pf_c0]
        d2 = levers[:, self.pf_c2] - levers[:, self.pf_c0]
        scalar = np.einsum("bfc,bfc->bf", e1, d2) - np.einsum("bfc,bfc->bf", d1, e2)
        blocks = d1[..., :, None] * e2[..., None, :] - d2[..., :, None] * e1[..., None, :]
        blocks += scalar[..., None, None] * np.eye(3)
        d_normal = (self.pf_sum @ blocks.transpose(1, 0, 2, 3).reshape(len(self.pf_face), -1))
        d_normal = d_normal.reshape(-1, batch, 3, 3).transpose(1, 0, 2, 3)  # (B, P, 3, 3)

        m = self.pair_marker
        u = unit[:, m]
        projected = d_normal - u[..., :, None] * np.einsum("bpc,bpca->bpa", u, d_normal)[..., None, :]
        scale = (lm.distances[m][None] / length[:, m])[..., None, None]
        return -skew(levers[:, self.pair_base]) + scale * projected


    # ------------------------------------------------------------------ normal equations
    def _build_normal_equations(self, sub: np.ndarray):
        """Index structures for assembling J^T W J from subtree moments (see ``normal_equations``).

        Landmark i's rigid joints R_i are an ancestor chain, so two rigid joints j, k of the same
        landmark lie on one chain and the landmarks that have both are those that have the deeper
        one: S(j) & S(k) = S(deeper). Sums over S(k) are subtree sums of per-landmark moments."""
        num_joints = self.rigid.shape[1]
        self.membership = self.rigid.T.astype(np.float64)  # (J, L): A[j, i] = j in R_i
        ancestor = sub.copy()  # ancestor[j, k]: j is k or above k
        # Rigid-rigid blocks (j, k) for j an ancestor-or-self of k, both orders; moments of S(k).
        pj, pk = np.nonzero(ancestor)
        rows, cols, deep, sources = [], [], [], []
        for j, k in zip(pj, pk):
            rows.append(j); cols.append(k); deep.append(k)
            if j != k:
                rows.append(k); cols.append(j); deep.append(k)
        self.rr_row, self.rr_col, self.rr_deep = (np.array(v, dtype=np.int64) for v in (rows, cols, deep))
        self.rr_transpose = self.rr_row > self.rr_col  # blocks below the diagonal are transposes
        self.rr_j = np.where(self.rr_transpose, self.rr_col, self.rr_row)  # the ancestor
        self.rr_k = np.where(self.rr_transpose, self.rr_row, self.rr_col)  # the deeper joint
        # Partial pairs against the rigid chain and against each other (same landmark).
        pr_pair, pr_joint = [], []
        pp_a, pp_b = [], []
        for p, (m, j) in enumerate(zip(self.pair_marker, self.pair_joint)):
            for k in np.flatnonzero(self.rigid[m]):
                pr_pair.append(p); pr_joint.append(k)
            for q in np.flatnonzero(self.pair_marker == m):
                pp_a.append(p); pp_b.append(q)
        self.pr_pair, self.pr_joint = np.array(pr_pair, dtype=np.int64), np.array(pr_joint, dtype=np.int64)
        self.pp_a, self.pp_b = np.array(pp_a, dtype=np.int64), np.array(pp_b, dtype=np.int64)
        # Every 3x3 contribution, in the order ``normal_equations`` stacks them, and its block.
        trans = num_joints
        pair_j = self.pair_joint
        blocks = ([(r, c) for r, c in zip(self.rr_row, self.rr_col)]
                  + [(j, trans) for j in range(num_joints)] + [(trans, j) for j in range(num_joints)] + [(trans, trans)]
                  + [(pair_j[p], k) for p, k in zip(self.pr_pair, self.pr_joint)]
                  + [(k, pair_j[p]) for p, k in zip(self.pr_pair, self.pr_joint)]
                  + [(pair_j[a], pair_j[b]) for a, b in zip(self.pp_a, self.pp_b)]
                  + [(pair_j[p], trans) for p in range(len(pair_j))] + [(trans, pair_j[p]) for p in range(len(pair_j))])
        unique = sorted(set(blocks))
        where = {b: u for u, b in enumerate(unique)}
        self.block_row = np.array([b[0] for b in unique], dtype=np.int64)
        self.block_col = np.array([b[1] for b in unique], dtype=np.int64)
        self.block_sum = sparse.csr_matrix((np.ones(len(blocks)), ([where[b] for b in blocks], np.arange(len(blocks)))),
                                           shape=(len(unique), len(blocks)))

    def normal_equations(self, result: LandmarkResult, betas, weights: np.ndarray, gvec: np.ndarray,
                         shape_jac: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(J^T W J, J^T gvec)`` without forming J: (B, P, P), (B, P).

        ``weights`` (B, L) per landmark; ``gvec`` (B, L, 3) per-landmark gradient of the energy in
        the landmark positions (W r for least squares). Parameters: 3J rotation increments, 3
        translation, then the shape if ``shape_jac`` (B, L, 3, S) is given. Equal, up to rounding,
        to building J with ``__call__`` and multiplying."""
        out = result.body
        x = result.landmarks  # (B, L, 3)
        c = out.joints  # (B, J, 3)
        batch, num_landmarks = x.shape[:2]
        num_joints = c.shape[1]
        w = weights
        wx = w[..., None] * x
        cross_xg = np.cross(x, gvec)
        feats = np.concatenate([w[..., None], wx, (wx[..., :, None] * x[..., None, :]).reshape(batch, num_landmarks, 9),
                                gvec, cross_xg], axis=-1)  # (B, L, 19)
        moments = np.matmul(self.membership, feats)  # (B, J, 19) sums over S(j)
        m0, m1 = moments[..., 0], moments[..., 1:4]
        m2 = moments[..., 4:13].reshape(batch, num_joints, 3, 3)
        g1, g2 = moments[..., 13:16], moments[..., 16:19]

        # Rigid-rigid blocks: sum W ((a.b) I - b a^T), a = c_j - x, b = c_k - x over S(k).
        cj, ck = c[:, self.rr_j], c[:, self.rr_k]
        k = self.rr_k
        n0, n1, n2 = m0[:, k], m1[:, k], m2[:, k]
        dot = n0 * np.einsum("brc,brc->br", cj, ck) - np.einsum("brc,brc->br", cj + ck, n1) + np.trace(n2, axis1=-2, axis2=-1)
        outer = (n0[..., None, None] * ck[..., :, None] * cj[..., None, :] - ck[..., :, None] * n1[..., None, :]
                 - n1[..., :, None] * cj[..., None, :] + n2)
        rr = dot[..., None, None] * np.eye(3) - outer
        rr = np.where(self.rr_transpose[None, :, None, None], np.swapaxes(rr, -1, -2), rr)
        # Rotation-translation: sum W [c_j - x]^T = -[m0 c_j - m1]x; translation-translation: sum W I.
        rt = -skew(m0[..., None] * c - m1)  # (B, J, 3, 3) block (j, T)
        tt = (w.sum(-1))[:, None, None, None] * np.eye(3)
        pieces = [rr, rt, np.swapaxes(rt, -1, -2), tt]
        gradient = np.empty((batch, 3 * num_joints + 3))
        gradient[:, :3 * num_joints] = (np.cross(g1, c) + g2).reshape(batch, -1)  # -c_j x g1 + g2
        gradient[:, 3 * num_joints:] = gvec.sum(1)

        if len(self.pair_marker):
            q = self._partial_blocks(result, betas)  # (B, P, 3, 3)
            wp = w[:, self.pair_marker][..., None, None]
            q_t = np.swapaxes(q, -1, -2)
            # partial x rigid: W Q^T [c_k - x]x and its transpose
            lever = c[:, self.pr_joint] - x[:, self.pair_marker[self.pr_pair]]
            pr = wp[:, self.pr_pair] * (q_t[:, self.pr_pair] @ skew(lever))
            pp = wp[:, self.pp_a] * (q_t[:, self.pp_a] @ q[:, self.pp_b])
            pt = wp * q_t
            pieces += [pr, np.swapaxes(pr, -1, -2), pp, pt, np.swapaxes(pt, -1, -2)]
            np.add.at(gradient.reshape(batch, -1, 3), (slice(None), self.pair_joint),
                      np.einsum("bpac,bpc->bpa", q_t, gvec[:, self.pair_marker]))
        stacked = np.concatenate(pieces, axis=1)  # (B, N, 3, 3)
        summed = self.block_sum @ stacked.transpose(1, 0, 2, 3).reshape(stacked.shape[1], -1)
        hessian = np.zeros((batch, num_joints + 1, 3, num_joints + 1, 3))
        hessian[:, self.block_row, :, self.block_col, :] = summed.reshape(-1, batch, 3, 3)
        size = 3 * num_joints + 3
        hessian = hessian.reshape(batch, size, size)
        if shape_jac is None:
            return hessian, gradient
        return self._with_shape(result, hessian, gradient, w, gvec, shape_jac, betas)

    def _with_shape(self, result, hessian, gradient, w, gvec, shape_jac, betas):
        """Border the pose system with shape columns: H_theta_beta, H_beta_beta, g_beta."""
        x = result.landmarks
        c = result.body.joints
        batch, num_landmarks = x.shape[:2]
        num_joints = c.shape[1]
        nb = shape_jac.shape[-1]
        ws = w[..., None, None] * shape_jac  # (B, L, 3, S)
        xs = np.stack([x[..., 1, None] * ws[..., 2, :] - x[..., 2, None] * ws[..., 1, :],
                       x[..., 2, None] * ws[..., 0, :] - x[..., 0, None] * ws[..., 2, :],
                       x[..., 0, None] * ws[..., 1, :] - x[..., 1, None] * ws[..., 0, :]], axis=-2)  # [x]x W S
        feats = np.concatenate([ws.reshape(batch, num_landmarks, -1), xs.reshape(batch, num_landmarks, -1)], axis=-1)
        moments = np.matmul(self.membership, feats).reshape(batch, num_joints, 2, 3, nb)
        # sum_{S(j)} W [c_j - x]x^T S = -[c_j]x sum W S + sum [x]x W S
        h_rb = -skew(c) @ moments[:, :, 0] + moments[:, :, 1]  # (B, J, 3, S)
        if len(self.pair_marker):
            q = self._partial_blocks(result, betas)
            contrib = np.swapaxes(q, -1, -2) @ ws[:, self.pair_marker]  # (B, P, 3, S)
            np.add.at(h_rb, (slice(None), self.pair_joint), contrib)
        h_tb = ws.sum(1)  # (B, 3, S)
        sj = shape_jac.reshape(batch, -1, nb)
        h_bb = np.matmul(np.swapaxes(sj, 1, 2), (w[..., None, None] * shape_jac).reshape(batch, -1, nb))
        g_b = np.matmul(gvec.reshape(batch, 1, -1), sj)[:, 0]
        size = 3 * num_joints + 3
        full = np.zeros((batch, size + nb, size + nb))
        full[:, :size, :size] = hessian
        border = np.concatenate([h_rb.reshape(batch, 3 * num_joints, nb), h_tb], axis=1)
        full[:, :size, size:] = border
        full[:, size:, :size] = np.swapaxes(border, 1, 2)
        full[:, size:, size:] = h_bb
        return full, np.concatenate([gradient, g_b], axis=1)


class ShapeJacobian:
    """d landmarks / d beta at fixed local rotations and translation: ``(result, betas) -> (B, L, 3, S)``."""

    def __init__(self, landmarks: LayoutLandmarks):
        self.landmarks = lm = landmarks
        body = lm.body
        self.support_shapedirs = body.shapedirs[lm.support_vertices]  # (S, 3, NB)
        self.support_weights = body.weights[lm.support_vertices]  # (S, J)
        self.num_params = body.num_betas

    def joint_derivatives(self, rotations: np.ndarray) -> np.ndarray:
        """(B, J, 3, NB): d posed joint position / d beta (G_j = G_p + R_p (J_j - J_p))."""
        body = self.landmarks.body
        jd = body.jointdirs
        out = np.empty(rotations.shape[:2] + jd.shape[1:])
        out[:, 0] = jd[0]
        for j in range(1, body.num_joints):
            p = body.parents[j]
            out[:, j] = out[:, p] + rotations[:, p] @ (jd[j] - jd[p])
        return out

    def __call__(self, result: LandmarkResult, betas=None) -> np.ndarray:
        lm = self.landmarks
        body = lm.body
        out = result.body
        rot = out.rotations
        d_joints = self.joint_derivatives(rot)  # (B, J, 3, NB)
        # Posed vertex v = sum_k w_vk [R_k (x_v - J_k) + G_k].
        per_joint = d_joints - rot @ body.jointdirs[None]  # (B, J, 3, NB)
        batch, num_joints = rot.shape[:2]
        nb = self.num_params
        blended_rot = np.matmul(self.support_weights, rot.reshape(batch, num_joints, 9)).reshape(batch, -1, 3, 3)
        d_vertices = blended_rot @ self.support_shapedirs[None] + np.matmul(
            self.support_weights, per_joint.reshape(batch, num_joints, 3 * nb)).reshape(batch, -1, 3, nb)

        faces = lm.support_faces
        posed = out.vertices
        e1 = posed[:, faces[:, 1]] - posed[:, faces[:, 0]]
        e2 = posed[:, faces[:, 2]] - posed[:, faces[:, 0]]
        de1 = d_vertices[:, faces[:, 1]] - d_vertices[:, faces[:, 0]]  # (B, F, 3, NB)
        de2 = d_vertices[:, faces[:, 2]] - d_vertices[:, faces[:, 0]]
        d_cross = _cross3(de1, e2[..., None]) + _cross3(e1[..., None], de2)  # (B, F, 3, NB)
        normal = lm.sum_over_marker_faces(np.cross(e1, e2))
        d_normal = lm.sum_over_marker_faces(d_cross)  # (B, M, 3, NB)
        length = np.linalg.norm(normal, axis=-1)
        unit = normal / length[..., None]
        d_unit = (d_normal - unit[..., None] * np.einsum("bmc,bmcn->bmn", unit, d_normal)[:, :, None]) / length[..., None, None]
        d_markers = d_vertices[:, lm.marker_in_support] + lm.distances[None, :, None, None] * d_unit
        return np.concatenate([d_markers, d_joints[:, lm.joint_ids]], axis=1)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along axis -2 (vectors laid out as (..., 3, N)), broadcasting."""
    return np.stack([a[..., 1, :] * b[..., 2, :] - a[..., 2, :] * b[..., 1, :],
                     a[..., 2, :] * b[..., 0, :] - a[..., 0, :] * b[..., 2, :],
                     a[..., 0, :] * b[..., 1, :] - a[..., 1, :] * b[..., 0, :]], axis=-2)
