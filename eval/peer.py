"""The peer a user would pick instead of the one-shot memory: detect the person's arms (BlazePose,
``oneshot.pose``), then retarget their directions onto the robot's joints through the project's own
kinematics (``robots.examiner.retarget``), with no learning and no taught pairs.

It reads the ``pose_dirs`` head of a pool (``eval.views.POSE_HEADS``): the detected unit directions
of both upper arms and forearms in the person's frame. Where nobody was found (a zero key) the peer
answers the robot's rest pose (``robots.icub.sim.rest_pose``, the legal pose the live system holds
when it has no answer).
"""

from __future__ import annotations

import numpy as np

from eval.pools import Games
from eval.scoring import score
from robots.icub.sim import rest_pose

PEER_HEAD = "pose_dirs"


def peer_poses(keys: np.ndarray) -> np.ndarray:
    """(..., 10) robot poses [deg] retargeted from ``pose_dirs`` keys (..., 12); rest where a key is 0."""
    from robots.examiner.retarget import robot_pose_from_directions

    keys = np.asarray(keys, np.float64)
    flat = keys.reshape(-1, 12)
    found = np.all(np.isfinite(flat), -1) & (np.linalg.norm(flat.reshape(-1, 4, 3), axis=-1).min(-1) > 0.5)
    out = np.tile(rest_pose(), (len(flat), 1))
    if found.any():
        out[found] = robot_pose_from_directions(flat[found].reshape(-1, 2, 2, 3))
    return out.reshape(keys.shape[:-1] + (10,))


def peer_results(games: Games) -> dict:
    """{metric: (1, L, G)} of the peer on the games' test poses at every level (the layout of a
    method at one pair count in ``eval.trials.evaluate``), from the games' pool of ``pose_dirs``."""
    pool = games.pool
    cond, test = np.asarray(games.condition), np.asarray(games.test)
    feats = np.asarray(pool.features)  # (B, L, K, 12)
    queries = np.stack([feats[c][:, t] for c, t in zip(cond, test)])  # (G, L, T, 12)
    answered = peer_poses(queries).astype(np.float32)
    metrics = score(answered, np.asarray(pool.poses)[test], lambda p: p, blocks=False)
    return {m: np.asarray(v)[None] for m, v in metrics.items()}
