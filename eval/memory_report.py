"""A saved memory looked at (``oneshot memory show``): its size and config, statistics of its keys,
the poses it was taught (G of each stored latent), and a contact sheet that draws them.

The key statistics, over the stored keys K (count, n), in float64:

- ``norm``: min, median and max of |k|;
- ``cosine``: the mean, min and max cosine of two different keys (how alike the images look to F;
  near 1: F hardly tells them apart);
- ``nearest_cosine``: each key's cosine with its nearest other key, min / median / max (a maximum
  near 1 is a pair taught twice from the same image);
- ``shared``: |mean key| / mean |k|, how much of a key every key shares (1: one direction);
- ``self_weight``: the attention weight each stored key, used as the query, gives its own pair
  (mean and min; near 1: USE on a taught image returns its latent, below 1/2: the pairs blur);
- ``leave_one_out``: each pair answered by the memory without it (the other pairs only), the mean
  error |v - A_(-i)(k)| in latent units and, with G, the mean NMAE8 between G of the answer and
  G(v): how well the taught pairs predict one another.

``self_weight`` and ``leave_one_out`` go through ``oneshot.memory`` itself (the memory's own
similarity, scale, centring and top-k), over at most ``MAX_QUERIES`` keys.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from oneshot import memory as M
from robots.icub import constants as C

MAX_QUERIES = 2048
"""Self-weight and leave-one-out use at most this many stored keys as queries (the first ones)."""

MAX_TILES = 100
"""A contact sheet draws at most this many pairs (the first ones)."""

SHORT_JOINTS = tuple(f"{s[0].upper()}{i}" for s in C.SIDES for i in range(C.N_POSE_PER_ARM))
"""Short names of the 10 pose numbers for tables: R0..R4, L0..L4."""


def key_statistics(memory: M.Memory) -> dict:
    """The statistics of the module docstring but ``leave_one_out`` ({} for an empty memory)."""
    keys, _ = M.pairs(memory)
    k = keys.astype(np.float64)
    if len(k) == 0:
        return {}
    norms = np.linalg.norm(k, axis=1)
    out = {"norm": {"min": float(norms.min()), "median": float(np.median(norms)), "max": float(norms.max())},
           "shared": float(np.linalg.norm(k.mean(0)) / max(norms.mean(), np.finfo(float).tiny))}
    if len(k) >= 2:
        unit = k / np.maximum(norms, np.finfo(float).tiny)[:, None]
        cos = unit @ unit.T
        off = cos[~np.eye(len(k), dtype=bool)]
        np.fill_diagonal(cos, -np.inf)
        near = cos.max(axis=1)
        out["cosine"] = {"mean": float(off.mean()), "min": float(off.min()), "max": float(off.max())}
        out["nearest_cosine"] = {"min": float(near.min()), "median": float(np.median(near)), "max": float(near.max())}
    out["self_weight"] = _self_weight(memory)
    return out


def _stored(memory: M.Memory) -> M.Memory:
    """The memory's pairs, oldest first, in slots 0 .. count-1 (its scale and query state kept)."""
    return M.resize(memory, memory.config.capacity + 1) if memory.config.full == "ring" else memory


def _self_weight(memory: M.Memory) -> dict:
    mem = _stored(memory)
    n = min(int(mem.count), MAX_QUERIES)
    weights = np.asarray(M.attend(mem, mem.keys[:n]).weights)
    own = weights[np.arange(n), np.arange(n)]
    return {"mean": float(own.mean()), "min": float(own.min()), "queries": n}


def leave_one_out(memory: M.Memory, generator=None) -> dict | None:
    """Each of the first ``MAX_QUERIES`` pairs answered by the others (module docstring); None with
    fewer than two pairs. A slot bias of -inf on the pair's own slot takes it out of the softmax."""
    mem = _stored(memory)
    count = int(mem.count)
    if count < 2:
        return None
    n = min(count, MAX_QUERIES)
    cap = mem.config.capacity
    bias = jnp.where(jnp.eye(n, cap, dtype=bool), -jnp.inf, 0.0).astype(mem.keys.dtype)
    answers = jax.vmap(lambda q, b: M.use(mem, q, slot_bias=b))(mem.keys[:n], bias)
    values = mem.values[:n]
    out = {"latent_error": float(jnp.mean(jnp.linalg.norm(answers - values, axis=-1))), "queries": n}
    if generator is not None:
        from eval.metrics import nmae

        out["nmae8"] = float(jnp.mean(nmae(generator.g(answers), generator.g(values))))
    return out


def poses_taught(memory: M.Memory, generator) -> tuple[np.ndarray, np.ndarray]:
    """(latents (count, m), poses G(latent) (count, 10) [deg]) of the stored pairs, oldest first."""
    _, values = M.pairs(memory)
    poses = np.asarray(jax.jit(generator.g)(jnp.asarray(values)), np.float64) if len(values) else np.zeros((0, 10))
    return values, poses


def _range(d: dict, keys=("min", "median", "max"), fmt: str = ".4g") -> str:
    return ", ".join(f"{k} {d[k]:{fmt}}" for k in keys if k in d)


def report_lines(path, memory: M.Memory, meta: dict | None, generator, stats: dict, loo: dict | None) -> list[str]:
    """The text of ``oneshot memory show``: size, config, F and G, key statistics, poses taught."""
    from eval.session import describe_features

    cfg = memory.config
    lines = [f"memory {path}",
             f"  size: {int(memory.count)} / {cfg.capacity} pairs ({int(memory.written)} written, "
             f"when full: {cfg.full})",
             "  config: " + ", ".join(f"{k}={v}" for k, v in cfg.to_dict().items())]
    d = float(np.exp(np.asarray(memory.log_scale, np.float64)))
    what = "t (cosine temperature)" if cfg.similarity == "cosine" else "d (dot-product scale)"
    lines.append(f"  {what} = {d:.6g}" + ("" if not cfg.center_queries else
                 f"; query centre: weight of the key mean {float(memory.query_decay):.4g}"))
    features = (meta or {}).get("features")
    gen = (meta or {}).get("generator") or {}
    lines.append(f"  F: {describe_features(features)}" + (f" (identity {features['identity']})" if features else ""))
    lines.append(f"  G: {Path(generator.folder).name} (latent size {generator.latent_dim}"
                 + (f"; recorded: {gen.get('folder')}, dataset step {gen.get('dataset_step_mm')} mm, "
                    f"{gen.get('dataset_samples')} samples" if gen else "; not recorded in the file") + ")")
    for key in ("memory_options", "taught_from", "poses_csv", "merged_from"):
        if meta and key in meta:
            lines.append(f"  {key.replace('_', ' ')}: {meta[key]}")
    if stats:
        lines.append(f"  keys: n = {cfg.key_dim}; |k| {_range(stats['norm'])}; shared direction "
                     f"|mean k| / mean |k| = {stats['shared']:.4f}")
        if "cosine" in stats:
            lines.append(f"  cosine of two keys: {_range(stats['cosine'], ('mean', 'min', 'max'), '.4f')}; "
                         f"with the nearest other key: {_range(stats['nearest_cosine'], fmt='.4f')}")
        sw = stats["self_weight"]
        lines.append(f"  weight a stored key gives its own pair: mean {sw['mean']:.4f}, min {sw['min']:.4f}"
                     f" ({sw['queries']} keys)")
    if loo:
        lines.append(f"  leave one out ({loo['queries']} pairs, each answered by the others): latent error "
                     f"{loo['latent_error']:.4f}" + (f", NMAE8 {100 * loo['nmae8']:.2f}%" if "nmae8" in loo else ""))
    return lines


def pose_table(latents: np.ndarray, poses: np.ndarray) -> list[str]:
    """One line per pair: its latent and G(latent) [deg]; the header names the joints."""
    m = latents.shape[1] if latents.ndim == 2 else 0
    legend = ", ".join(f"{s}={n}" for s, n in zip(SHORT_JOINTS, C.POSE_JOINTS))
    head = f"{'pair':>5}" + "".join(f"{f'latent_{j}':>10}" for j in range(m)) + "".join(f"{s:>8}" for s in SHORT_JOINTS)
    lines = [f"poses taught, G of each stored latent [deg] ({legend}):", head]
    for i, (v, p) in enumerate(zip(latents, poses)):
        lines.append(f"{i:>5}" + "".join(f"{x:>10.4f}" for x in v) + "".join(f"{x:>8.1f}" for x in p))
    return lines


TITLE, STRIP = 48, 40
"""Heights of a contact sheet's title strip and of each tile's caption strip [px]."""


def pose_renderer(size: int = 240):
    """A ``robots.icub.model.PoseRenderer`` for :func:`draw_pose` pictures of side ``size``."""
    from robots.icub.model import PoseRenderer

    return PoseRenderer("front", round(size * 4 / 3), round(size * 4 / 3))


def draw_pose(renderer, pose, size: int = 240) -> np.ndarray:
    """The iCub in ``pose`` [deg] from the front, the square its arms reach: rendered by a
    :func:`pose_renderer` a third larger, then cut out. (size, size, 3) uint8 BGR."""
    wide = round(size * 4 / 3)
    top, left = round(wide / 8), (wide - size) // 2
    return renderer(pose)[top:top + size, left:left + size]


def tile_box(i: int, columns: int, size: int = 240) -> tuple[int, int]:
    """(y, x) of the top-left corner of pair ``i``'s picture in a contact sheet."""
    r, c = divmod(i, columns)
    return TITLE + r * (size + STRIP), c * size


def contact_sheet(latents: np.ndarray, poses: np.ndarray, title: str = "", columns: int = 6,
                  size: int = 240) -> np.ndarray:
    """The taught poses drawn (:func:`draw_pose`), one tile per pair with a caption strip ("pair i"
    and its latent v), under a title strip. (TITLE + rows * (size + STRIP), max(columns * size,
    480), 3) uint8 BGR; at most ``MAX_TILES`` tiles, ``columns`` of them a row."""
    import cv2

    n = min(len(poses), MAX_TILES)
    columns = max(1, min(columns, n))
    rows = -(-n // columns)
    sheet = np.full((TITLE + rows * (size + STRIP), max(columns * size, 480), 3), 255, np.uint8)
    note = "the iCub faces you: its right arm is on the left of each picture"
    for k, line in enumerate((title, note if n else "no pairs")):
        cv2.putText(sheet, line, (6, 18 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    renderer = pose_renderer(size)
    try:
        for i in range(n):
            y, x = tile_box(i, columns, size)
            sheet[y:y + size, x:x + size] = draw_pose(renderer, poses[i], size)
            text = f"v = ({', '.join(f'{z:+.2f}' for z in latents[i])})"
            for k, line in enumerate((f"pair {i}", text)):
                cv2.putText(sheet, line, (x + 6, y + size + 16 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                            (0, 0, 0), 1, cv2.LINE_AA)
    finally:
        renderer.close()
    return sheet
