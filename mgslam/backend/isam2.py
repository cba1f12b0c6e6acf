"""The incremental solver: iSAM2 over linearized edge batches, relinearized per batch."""

from __future__ import annotations

import time
from collections.abc import Iterable

import gtsam
import numpy as np

from mgslam.backend.solvers import (
    D,
    EdgeBatch,
    GraphBackend,
    UpdateStats,
    X,
    key_symbol,
    named_key,
    solver_message,
)
from mgslam.errors import MgslamError
from mgslam.factors.batches import BatchKind
from mgslam.factors.reprojection import pair_quadratics, relative_motion


class ISAM2Backend(GraphBackend):
    """Incremental smoothing over linearized edge batches.

    Each edge batch enters ISAM2 as the Gauss-Newton quadratic of its edges (a HessianFactor in
    a LinearContainerFactor), computed with the vectorized analytic Jacobians; the dense
    2n x (12 + m) Jacobian of the nonlinear pair factor never reaches ISAM2's elimination. A batch
    is relinearized when the host-to-target relative pose or the depths have moved past the
    relinearization thresholds since its linearization (see ``_moved``): window batches after
    every update, the others when ``relinearize`` asks (after a loop closure). That is ISAM2's
    fluid relinearization, done per batch in numpy instead of per factor through Python
    callbacks.
    """

    RECENT_POSES = 4  # eliminated last (see _ordering)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.isam = self._new_isam()
        self._nonlinear_poses: set[int] = set()  # pose keys of factors other than containers
        self._held = gtsam.KeyList()  # every other variable: ISAM2 keeps its linearization point
        self._held_depths = gtsam.KeyList()  # the depth vectors among them
        self._held_keys: set[int] = set()
        self._release_poses = False  # the next update relinearizes every moved pose
        self._batches_relinearized = 0  # scheduled since the last update
        self._groups = gtsam.KeyGroupMap()  # see _ordering
        self._poses: list[int] = []  # every pose, oldest first
        self._pose_groups: dict[int, int] = {}  # the poses' groups in _groups
        self._ordered: list[int] = []  # the poses given groups above 1
        self._estimates: dict[int, np.ndarray] = {}  # read since the last update

    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        # The reprojection factors are linear containers: ISAM2's own relinearization would only
        # re-shift them, so it relinearizes only the poses of nonlinear factors (the gauge and
        # the anchors) past this threshold and holds every other variable (see ``_held``).
        params.setRelinearizeThreshold(0.1)
        params.relinearizeSkip = self.relinearize_skip
        params.enableRelinearization = True
        return gtsam.ISAM2(params)

    def _factors_added(self, factors: list[gtsam.NonlinearFactor]) -> None:
        """Poses of nonlinear factors are relinearized by ISAM2: no longer held."""
        for factor in factors:
            if not isinstance(factor, gtsam.LinearContainerFactor):
                for key in factor.keys():
                    if key_symbol(key)[0] == "x":
                        self._nonlinear_poses.add(key)
                        if key in self._held_keys:
                            self._held_keys.discard(key)
                            self._held.remove(key)

    def _hold_new_variables(self) -> None:
        """Hold the linearization point of the new variables that no nonlinear factor uses.

        Their containers are relinearized by ``_moved``; ISAM2 relinearizing the variable would
        only move the point the containers are shifted to. A pose far from the window drifts
        with the trajectory's scale, and relinearizing such poses re-eliminated most of the
        tree (measured on the three-lap loop: 97 against 13 ms per update)."""
        for key in self._new_values.keys():
            if key not in self._nonlinear_poses and key not in self._held_keys:
                self._held_keys.add(key)
                self._held.push_back(key)
                if key_symbol(key)[0] == "d":
                    self._held_depths.push_back(key)

    def _edge_factors(self, batches: list[EdgeBatch]) -> list[gtsam.NonlinearFactor]:
        """The batches' quadratics at the current estimate, built together, in containers."""
        poses, depths = self._estimates_of(batches)
        points = [(poses[b.host], poses[b.target], depths[b.host]) for b in batches]
        quadratics = pair_quadratics([b.edges for b in batches], points)
        values = gtsam.Values()  # one linearization point (each container copies its keys)
        for i, pose in poses.items():
            values.insert(X(i), gtsam.Pose3(pose))
        for host, vector in depths.items():
            values.insert(D(host), vector)
        for batch, point in zip(batches, points, strict=True):
            batch.linear_point = point
        return [
            gtsam.LinearContainerFactor(
                quadratic.factor((X(batch.host), X(batch.target), D(batch.host))), values
            )
            for batch, quadratic in zip(batches, quadratics, strict=True)
        ]

    def _estimates_of(
        self, batches: list[EdgeBatch]
    ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """Current poses of the batches' frames and depth vectors of their hosts, by frame."""
        frames = dict.fromkeys(i for b in batches for i in (b.host, b.target))
        hosts = dict.fromkeys(b.host for b in batches)
        return {i: self.pose(i) for i in frames}, {h: self.host_depths(h) for h in hosts}

    def _moved(self, batches: list[EdgeBatch], rigid: bool = False) -> np.ndarray:
        """Which batches' poses or depths moved past the thresholds since linearization; with
        ``rigid``, only their relative pose (host in target) counts, not both poses moving
        together, against ``loop_relinearize_threshold``.

        Moving host and target together needs no relinearization: the edges' errors depend on
        the relative pose only, so their right-perturbation Jacobians are unchanged, and the
        linear container's error is unchanged too, because the Jacobians annihilate that
        motion's local coordinates (exactly, with gtsam's Expmap chart). A loop correction
        moves long stretches of the trajectory nearly rigidly, and its looser threshold bounds
        the work of a global optimization (measured on the three-lap loop: 0.2 against 0.05
        map units, median 0.15 against 0.45 s, the same ATE). Within the window, where poses
        move little, the stricter test on each pose keeps linearizations fresher (measured:
        1.7 cm against 2.5 cm median ATE over four seeds of the built-in loop)."""
        if not batches:
            return np.zeros(0, dtype=bool)
        points = [b.linear_point for b in batches]
        assert all(p is not None for p in points)
        poses, depths = self._estimates_of(batches)
        depth_moved = np.array(
            [
                np.abs(depths[b.host] - p[2]).max() > self.depth_relinearize_threshold
                for b, p in zip(batches, points, strict=True)
            ]
        )
        host = np.stack([poses[b.host] for b in batches])
        target = np.stack([poses[b.target] for b in batches])
        m_host, m_target = np.stack([p[0] for p in points]), np.stack([p[1] for p in points])
        if rigid:
            moved = self._apart(
                *relative_motion(m_host, m_target),
                *relative_motion(host, target),
                self.loop_relinearize_threshold,
            )
        else:
            limit = self.relinearize_threshold
            moved = self._apart(*_split(m_host), *_split(host), limit)
            moved |= self._apart(*_split(m_target), *_split(target), limit)
        return depth_moved | moved

    @staticmethod
    def _apart(
        r_a: np.ndarray, t_a: np.ndarray, r_b: np.ndarray, t_b: np.ndarray, limit: float
    ) -> np.ndarray:
        """Which of two stacks of rigid motions (rotations (n, 3, 3), translations (n, 3))
        differ past ``limit`` (rad, map units)."""
        # |R_a - R_b|_F = 2 sqrt(2) sin(angle / 2) ~ sqrt(2) angle
        rotation = np.linalg.norm(r_a - r_b, axis=(1, 2))
        return (rotation > np.sqrt(2) * limit) | (np.linalg.norm(t_a - t_b, axis=1) > limit)

    def relinearize(self, kinds: Iterable[BatchKind] | None = None, rigid: bool = False) -> int:
        """Schedule the relinearization of moved edge batches of ``kinds`` (default: all, and
        then ISAM2 relinearizes every moved pose at the next update too); ``rigid`` leaves out
        batches whose host and target moved together (see ``_moved``)."""
        wanted = None if kinds is None else {BatchKind(k) for k in kinds}
        names = [
            name
            for name in self.edge_batches
            if (wanted is None or self.registry[name].kind in wanted)
            and not self.registry.is_pending(name)
        ]
        count = self._relinearize_moved(names, rigid)
        self._batches_relinearized += count
        self._release_poses |= kinds is None
        return count

    def _relinearize_moved(self, names: list[str], rigid: bool = False) -> int:
        """Schedule the relinearization of those solved batches ``names`` that moved."""
        flags = self._moved([self.edge_batches[name] for name in names], rigid)
        moved = [name for name, flag in zip(names, flags, strict=True) if flag]
        factors = self._edge_factors([self.edge_batches[name] for name in moved])
        for name, factor in zip(moved, factors, strict=True):
            self.registry.relinearize(name, [factor])
        return len(moved)

    def freeze(self, names: Iterable[str]) -> None:
        """Freeze batches at a fresh linearization (frozen batches are rarely revisited)."""
        names = list(names)
        self._relinearize_moved(
            [n for n in names if n in self.edge_batches and not self.registry.is_pending(n)]
        )
        super().freeze(names)

    def _isam_update(self) -> tuple[gtsam.ISAM2Result, int, int]:
        """One ISAM2 update with the pending changes; also the factors added and removed."""
        new_factors, remove = self.registry.pending()
        self._hold_new_variables()
        # after a loop correction the poses have moved far from their linearization points,
        # where the containers' shift (identity chart) would no longer be accurate
        release, self._release_poses = self._release_poses, False
        held = self._held_depths if release else self._held
        ordering = self._ordering(new_factors.keys().size())
        try:
            result = self.isam.update(
                new_factors, self._new_values, remove, ordering, held, None, release
            )
            self.registry.commit(list(result.getNewFactorsIndices()))
        except RuntimeError as exc:  # gtsam raises IndeterminantLinearSystem and others
            result = self._recover(exc, new_factors)
        self._new_values = gtsam.Values()
        self._estimates = {}
        return result, new_factors.size(), len(remove)

    def _recover(
        self, exc: RuntimeError, new_factors: gtsam.NonlinearFactorGraph
    ) -> gtsam.ISAM2Result:
        """A failed update leaves ISAM2 half-changed: rebuild it from every batch's factors at
        its linearization point. Where the graph itself is ill-posed, anchor more and more
        variables with weak priors at their current values (the variable gtsam named, then
        those of the new factors, then all) until it solves; the anchors stay, as batches."""
        message = solver_message(exc)
        values = self._rebuild_point()
        named = named_key(message)
        stages: list[list[int]] = [
            [],  # the rebuild alone
            [named] if named is not None and values.exists(named) else [],
            sorted(set(new_factors.keys()) | set(self._new_values.keys())),
            sorted(values.keys()),
        ]
        anchored: list[int] = []
        for number, stage in enumerate(stages):
            fresh = [k for k in stage if k not in anchored]
            if number and not fresh:  # nothing more to anchor: the same graph failed already
                continue
            if fresh:
                self._anchor(fresh, values)
                anchored.extend(fresh)
            self.registry.reschedule_all()
            graph, _ = self.registry.pending()
            isam = self._new_isam()
            try:
                result = isam.update(graph, values, [], self._groups, self._held, None, False)
            except RuntimeError:
                continue
            self.isam = isam
            self.registry.commit(list(result.getNewFactorsIndices()))
            names = [gtsam.DefaultKeyFormatter(k) for k in anchored]
            self.recoveries.append(
                {"update": len(self.history), "error": message, "anchored": names}
            )
            what = f", {len(names)} variable(s) anchored ({', '.join(names[:4])})" if names else ""
            self.warn(f"warning: iSAM2 update failed ({message}); solver rebuilt{what}")
            return result
        raise MgslamError(f"iSAM2 update failed and could not be recovered: {message}")

    def _rebuild_point(self) -> gtsam.Values:
        """Every variable at the linearization point of the (failed) ISAM2, new ones at their
        initial values; the linear containers carry their own points, so re-solving from here
        gives the last solution back."""
        theta = self.isam.getLinearizationPoint()
        values = gtsam.Values()
        for key in self._keys:
            source = theta if theta.exists(key) else self._new_values
            if key_symbol(key)[0] == "x":
                values.insert(key, source.atPose3(key))
            else:
                values.insert(key, source.atVector(key))
        return values

    def _anchor(self, keys: list[int], values: gtsam.Values) -> None:
        """Weak priors on ``keys`` at ``values``: poses as the anchors of dropped frames (unit
        sigma), depth vectors as their depth priors (a sigma as large as the value)."""
        factors: list[gtsam.NonlinearFactor] = []
        for key in keys:
            if key_symbol(key)[0] == "x":
                noise = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
                factors.append(gtsam.PriorFactorPose3(key, values.atPose3(key), noise))
            else:
                vector = values.atVector(key)
                sigmas = np.maximum(np.abs(vector), 1e-3)
                noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
                factors.append(gtsam.PriorFactorVector(key, vector, noise))
        self.set_batch(
            f"recovery{len(self.recoveries)}-{len(self.registry)}", BatchKind.PRIOR, factors
        )

    def prefetch(self) -> None:
        """Read every variable's estimate at once (one back-substitution over the whole tree);
        cheaper than one by one before reading most of them (a re-measurement after a loop)."""
        values = self.isam.calculateEstimate()
        for key in values.keys():
            if key not in self._estimates:
                if key_symbol(key)[0] == "x":
                    self._estimates[key] = values.atPose3(key).matrix()
                else:
                    self._estimates[key] = values.atVector(key)

    # iSAM2 gives single estimates cheaply; the tracker reads a few dozen of them per frame,
    # many twice, so they are kept until the next update
    def _current_pose(self, key: int) -> np.ndarray:
        if self._new_values.exists(key):
            return self._new_values.atPose3(key).matrix()
        if key not in self._estimates:
            self._estimates[key] = self.isam.calculateEstimatePose3(key).matrix()
        return self._estimates[key].copy()

    def _current_vector(self, key: int) -> np.ndarray:
        if self._new_values.exists(key):
            return self._new_values.atVector(key)
        if key not in self._estimates:
            self._estimates[key] = self.isam.calculateEstimateVector(key)
        return self._estimates[key].copy()

    def _ordering(self, limit: int) -> gtsam.KeyGroupMap:
        """Elimination groups of the re-eliminated variables: depth vectors first (each becomes
        a dense factor on its host and targets, the Schur complement), then the poses oldest
        first, the ``RECENT_POSES`` newest last, together. Left to itself, COLAMD counts a
        96-vector as one variable and may put depth vectors into large separators; with all
        older poses in one group it ordered old poses after newer ones, so that the Bayes tree
        became a chain from the newest frames down to old ones at the root, all of it
        re-eliminated by every update (fr1/xyz, 400 frames: a median of 147 variables per
        update, against 59 in time order). In time order, an update re-eliminates the path
        from its oldest host to the root. CCOLAMD needs group numbers below the number
        of variables it orders, at least ``limit`` (the new factors' keys): poses further back
        than that share group 1."""
        new, self._new_poses = self._new_poses, []
        self._poses.extend(new)
        top = max(limit - 1, 2)
        recent = self._poses[-self.RECENT_POSES :]
        older = self._poses[-(self.RECENT_POSES + top - 2) : -self.RECENT_POSES] if top > 2 else []
        groups = dict.fromkeys([*self._ordered, *new], 1)
        groups.update((i, top - 1 - rank) for rank, i in enumerate(reversed(older)))
        groups.update(dict.fromkeys(recent, top))
        for i, group in groups.items():
            if self._pose_groups.get(i) != group:
                self._groups.erase(X(i))
                self._groups.insert2(X(i), group)
                self._pose_groups[i] = group
        self._ordered = [i for i, group in groups.items() if group > 1]
        return self._groups

    def update(self, extra_iterations: int = 0) -> UpdateStats:
        """Solve with the pending changes, then up to ``extra_iterations`` rounds of
        relinearizing moved window and loop batches and solving again."""
        start = time.perf_counter()
        result, added, removed = self._isam_update()
        relinearized, cliques = result.getVariablesRelinearized(), result.getCliques()
        for _ in range(extra_iterations):
            if self.relinearize([BatchKind.WINDOW, BatchKind.LOOP]) == 0:
                break
            result, more_added, more_removed = self._isam_update()
            added, removed = added + more_added, removed + more_removed
            relinearized += result.getVariablesRelinearized()
        stats = UpdateStats(
            time.perf_counter() - start,
            added,
            removed,
            relinearized,
            cliques,
            self._batches_relinearized,
        )
        self._batches_relinearized = 0
        self.history.append(stats)
        return stats


def _split(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations and translations of a stack (n, 4, 4) of poses."""
    return poses[:, :3, :3], poses[:, :3, 3]
