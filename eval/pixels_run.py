"""``oneshot gradients --pixels``: saliency maps and the adversarial probe of the paper's §5 claim
("a change of wall colour or dress cannot fool the system"), on the demo's examiner images.

What it works on. The demo's embedded defaults (its G, DINOv2-S/14 read from the ONNX file into
``oneshot.extractor.jax_vit``) and its cached pools of one split (``split``: ``test``, the demo's
held-out people x rooms, by default; ``selection`` for trying settings). Image k is test pose
``k // B`` of the first held-out game of base condition ``k % B`` (B base conditions, the demo's
own draw of games), at level ``same``, re-rendered exactly as the pool rendered it (its pose id and
take; its features are checked against the pool's). Its memory is that game's genuine taught
pairs, ACQUIREd as the game does (keys: the pool's features of the examiner's copies, values: the
latents the robot showed); its session is that game's T test images at ``same``, the attacked
one among them. Nothing is fitted or chosen on these images: the attack's settings are fixed
fields of :class:`PixelsConfig`.

Two rules: the paper's (CLS keys, dot product, d = n^(1/3)) and the project's default
(``eval.defaults``: ``pool4_relative`` keys, ``adaptive_cosine_m0.8_t0.05``).

Measured per image and rule:

* saliency (``eval.pixels.saliency``) of the answered shoulder and elbow angles, and the share of
  its mass on the examiner's pixels (MuJoCo's segmentation, ``World.examiner_masks``) and on the
  shirt's (the examiner's pixels that change when only the shirt's colour changes), against their
  share of the pixels F reads;
* the attack (``eval.pixels.attack``) on the whole image and, "a patch on the shirt", on the shirt's
  pixels only: the smallest eps of ``epsilons`` (grey levels of 255) at which the answer moves by
  ``threshold_deg`` or more on some moving joint, confirmed on the uint8 image through onnxruntime's
  F; and random signs of the largest eps on the same pixels as the control.

Context from the pools, with no attack: how far the same rule's answer moves when only the
level of change differs (light, clothing and room, another person): the share of the split's games'
test images whose answer moves by the threshold or more between ``same`` and each level.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval import pixels as P
from oneshot.errors import InputError

RULES = {"paper": ("cls", "paper"), "default": (None, None)}
"""Rule name -> (head, memory option set); the default's are ``eval.defaults``'s, read at run time."""

VARIANTS = ("image", "shirt")
"""What the attack may change: every pixel F reads, or the examiner's shirt's pixels only."""


@dataclasses.dataclass(frozen=True)
class PixelsConfig:
    """The pixel study's sizes (``oneshot gradients --pixels``).

    Attributes:
      images: N, the examiner images studied (one per base condition in turn).
      split: the demo's pools the images, memories and sessions come from: test (its held-out
        people x rooms) or selection (training conditions).
      pgd_steps: signed gradient steps of the attack at each eps (step 2.5 eps / steps).
      epsilons: the L-infinity radii tried, growing, in grey levels of 255.
      threshold_deg: the change of the answer on some moving joint that counts as fooled [deg].
      figure_images: images shown in the saliency figure.
      pixel_seed: the attack's random starts and the random control.
      quick: use the quick demo's dataset and pools (set by the quick preset).
    """

    images: int = 24
    split: str = dataclasses.field(default="test", metadata={"choices": ("test", "selection")})
    pgd_steps: int = 6
    epsilons: tuple[int, ...] = (1, 2, 4, 8)
    threshold_deg: float = 10.0
    figure_images: int = 4
    pixel_seed: int = 0
    quick: bool = dataclasses.field(default=False, metadata={"cli": False})

    @classmethod
    def small(cls) -> "PixelsConfig":
        """The quick preset (``--quick``): one image, two steps at eps 8, on the quick demo's pools."""
        return cls(images=1, pgd_steps=2, epsilons=(8,), figure_images=1, quick=True)

    def check(self) -> "PixelsConfig":
        """InputError (one line, naming the option) for a setting that cannot run."""
        for name in ("images", "pgd_steps", "figure_images"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        e = self.epsilons
        if not e or any(x < 1 or x > 255 for x in e) or any(b <= a for a, b in zip(e, e[1:])):
            raise InputError(f"--epsilons {','.join(map(str, e))}: expected growing grey levels in 1..255")
        if not 0 < self.threshold_deg < 360:
            raise InputError(f"--threshold-deg must be in (0, 360) degrees, got {self.threshold_deg:g}")
        if self.split not in ("test", "selection"):
            raise InputError(f"--split {self.split}: expected test or selection")
        return self


@dataclasses.dataclass
class _Image:
    """One studied image: where it comes from, its pixels and masks."""

    condition: int
    game: int
    index: int  # its row in the session (the game's test images)
    pose: int  # its pose's index in the pool
    image: np.ndarray  # (H, W, 3) uint8 BGR
    body: np.ndarray  # (H, W) bool, the examiner's pixels
    shirt: np.ndarray  # (H, W) bool, the shirt's


@dataclasses.dataclass
class _Data:
    spec: object
    generator: object
    extractor: object
    pools: dict  # {head: FeaturePool} at the spec's levels
    games: object  # the split's games (the demo's draw)
    images: list
    vit: tuple  # (ViTSpec, params on the device)


def run(out_dir: str | Path = "runs/gradients", cfg: PixelsConfig = PixelsConfig(), progress: bool = True,
        log=print) -> dict:
    """The study; writes ``pixels.json``, ``saliency.png`` and ``adversarial.png`` into ``out_dir``."""
    from eval import figures_pixels as FP
    from oneshot import io
    from oneshot.provenance import run_info
    from robots.scene import World, WorldConfig

    cfg.check()
    out_dir, t0 = Path(out_dir), time.perf_counter()
    with World(WorldConfig()) as world:
        data = _load(cfg, world, progress, log)
    timings = {"data_s": time.perf_counter() - t0}
    log(f"{len(data.images)} examiner images ready ({timings['data_s']:.1f} s): {cfg.split} split, level same")
    results = {"config": dataclasses.asdict(cfg), "benchmark": data.spec.to_json(), "split": cfg.split,
               "joints": list(P.SALIENCY_JOINTS), "rules": {}}
    maps = {}
    for name in RULES:
        t = time.perf_counter()
        rule, rmaps = _study_rule(name, cfg, data, log)
        results["rules"][name], maps[name] = rule, rmaps
        timings[f"{name}_s"] = time.perf_counter() - t
    results["natural_changes"] = _natural_changes(data, cfg)
    results["summary"] = _summary(results, cfg)
    figs = [FP.saliency_figure(data.images[: cfg.figure_images], maps, results, out_dir / "saliency.png"),
            FP.adversarial_figure(results, cfg, data.images[0].image, {n: m["adversarial"] for n, m in maps.items()},
                                  out_dir / "adversarial.png")]
    results["timings"] = {**timings, "total_s": time.perf_counter() - t0}
    results["run"] = run_info(cfg)
    io.write_json(out_dir / "pixels.json", io.jsonable(results))
    log(f"wrote {out_dir / 'pixels.json'}, " + ", ".join(str(f) for f in figs))
    return results


def _load(cfg: PixelsConfig, world, progress: bool, log) -> _Data:
    """G, F (onnxruntime and its ViT in JAX), the split's pools and games, and the images."""
    from eval import benchmark as B
    from eval.benchmark_run import models
    from eval.game import HEADS
    from eval.pools import at_levels
    from oneshot.extractor import read_vit
    from oneshot.extractor.jax_vit import compute_device

    spec = B.DemoSpec.quick() if cfg.quick else B.DemoSpec()
    generator, extractor, natural = models(spec, progress, lambda s: None)
    role = cfg.split
    raw, _, _ = B.load_pool(spec, role, world, extractor, generator, natural if role == "test" else np.zeros((0, 10)),
                            progress, heads=dict(HEADS), log=log)
    pools = {h: at_levels(p, tuple(spec.levels)) for h, p in raw.items()}
    teach = spec.teach_poses if role == "test" else spec.select_teach_poses
    games = B.draw_games(pools["cls"], "shown", teach, spec.tests_per_game, spec.games_per_condition
                         if role == "test" else spec.select_games_per_condition, spec.seed + 17)
    vspec, params = read_vit(extractor.path, extractor.output_name)
    vit = (vspec, jax.device_put(params, compute_device()))
    images = _images(cfg, spec, role, world, games, log)
    return _Data(spec, generator, extractor, pools, games, images, vit)


def _images(cfg: PixelsConfig, spec, role: str, world, games, log) -> list:
    """The N images (see the module docstring), rendered as the pool rendered them, with masks."""
    from eval import benchmark as B

    bases = B.base_conditions(spec, role)
    ids = B.role_pose_ids(spec, role, len(games.pool.poses))
    per = len(games) // len(bases)
    out = []
    for k in range(cfg.images):
        b, j = k % len(bases), (k // len(bases)) % games.test.shape[1]
        g = b * per + (k // len(bases) // games.test.shape[1]) % per
        t = int(games.test[g, j])
        cond = B.level_conditions(spec, bases[b], b)["same"]
        args = (games.pool.poses[t][None], cond)
        kw = {"takes": np.zeros(1, int), "ids": ids[t:t + 1]}
        image = world.render(*args, **kw)[0]
        body = world.examiner_masks(*args, **kw)[0]
        out.append(_Image(b, g, j, t, image, body, _shirt_mask(world, args, kw, body)))
    return out


def _shirt_mask(world, args, kw, body: np.ndarray) -> np.ndarray:
    """The examiner's pixels that change when only the shirt's colour changes (two renderings)."""
    pose, cond = args
    a, b = (world.render(pose, dataclasses.replace(cond, shirt_rgb=rgb), **kw)[0]
            for rgb in ((0.9, 0.1, 0.1), (0.1, 0.9, 0.9)))
    return body & (np.abs(a.astype(np.int16) - b).max(-1) > 8)


def _rule_setup(name: str, data: _Data):
    """(head name, (pool, relative), memory config, pipeline) of a rule."""
    from eval import defaults
    from eval.game import HEADS
    from eval.session import memory_config
    from oneshot.extractor.jax_vit import vit_tokens

    head, options = RULES[name]
    head, options = (head or defaults.WHOLE_IMAGE_HEAD), (options or defaults.WHOLE_IMAGE_MEMORY)
    hs = HEADS[head]
    pool, relative = hs if isinstance(hs, tuple) else (hs, False)
    pool_features = data.pools[head].features
    config = memory_config(1, pool_features.shape[-1], data.generator.latent_dim, options)
    vspec = data.vit[0]
    tokens = functools.partial(vit_tokens, spec=vspec)
    pipeline = P.Pipeline(lambda params, x: tokens(params, x), int(vspec.input_size or data.extractor.input_size),
                          int(pool), bool(relative))
    return head, options, (int(pool), bool(relative)), config, pipeline


def _study_rule(name: str, cfg: PixelsConfig, data: _Data, log) -> tuple[dict, dict]:
    """Saliency and attacks of every image under one rule: (its JSON, {"saliency": maps,
    "adversarial": {variant: the first image's perturbed image}})."""
    from oneshot import memory as M

    head, options, hspec, config, pipeline = _rule_setup(name, data)
    answer = P.answer_fn(pipeline, data.generator.g)
    fns = {"forward": jax.jit(answer), "step": P.objective_fn(answer),
           "saliency": jax.jit(functools.partial(P.saliency, answer)),
           "exact": jax.jit(P.feature_answer_fn(data.generator.g))}
    pool, params = data.pools[head], data.vit[1]
    h, w = data.images[0].image.shape[:2]
    seen = P.visible(h, w, pipeline.size)
    out = {"head": head, "memory_options": options, "memory": config.to_dict(), "images": []}
    maps = {"saliency": [], "adversarial": {}}
    for k, img in enumerate(data.images):
        t = time.perf_counter()
        teach, test = data.games.teach[img.game], data.games.test[img.game]
        memory = M.of_pairs(config, jnp.asarray(pool.features[img.condition, 0, teach]),
                            jnp.asarray(pool.latents[teach]))
        args = (params, memory, jnp.asarray(pool.features[img.condition, 0, test]), jnp.asarray(img.index))
        row, smap, adv = _study_image(cfg, data, fns, hspec, img, args, seen, k, list(RULES).index(name))
        row["pool_feature_rel_diff"] = float(np.max(np.abs(row.pop("_q") - pool.features[img.condition, 0, img.pose]))
                                             / np.max(np.abs(pool.features[img.condition, 0, img.pose])))
        out["images"].append(row)
        maps["saliency"].append(smap)
        if k == 0:
            maps["adversarial"] = adv
        log(f"  {name} image {k + 1}/{len(data.images)} ({time.perf_counter() - t:.1f} s): saliency on the "
            f"examiner {100 * row['saliency_body_share']:.0f}% (area {100 * row['body_area_share']:.0f}%); "
            + "; ".join(f"{v}: {_said(row['attack'][v], cfg)}" for v in VARIANTS))
    return out, maps


def _said(a: dict, cfg: PixelsConfig) -> str:
    if a["smallest_eps"] is not None:
        return f"fooled at eps {a['smallest_eps']}/255 ({a['change_deg'][str(a['smallest_eps'])]:.1f} deg)"
    return f"not fooled up to {cfg.epsilons[-1]}/255 (at most {max(a['change_deg'].values()):.1f} deg)"


def _study_image(cfg: PixelsConfig, data: _Data, fns: dict, hspec, img: _Image, args: tuple, seen: np.ndarray,
                 k: int, r: int) -> tuple[dict, np.ndarray, dict]:
    """One image under one rule: its row of the JSON, its saliency map, its perturbed images."""
    _, memory, session, index = args
    x = img.image.astype(np.float32)

    def exact_answer(image_u8):
        q = data.extractor.heads([image_u8], [hspec])[hspec][0]
        return np.asarray(fns["exact"](jnp.asarray(q), memory, session, index)), q

    clean, q = exact_answer(img.image)
    reference = np.asarray(fns["forward"](x, *args))

    def confirm(image_u8):
        return float(P.pose_change(exact_answer(image_u8)[0], clean))

    smap = np.asarray(fns["saliency"](x, *args), np.float64)
    body, shirt = img.body & seen, img.shirt & seen
    row = {"condition": img.condition, "game": img.game, "pose": img.pose, "_q": q,
           "true_pose_deg": np.asarray(data.games.pool.poses[img.pose]), "clean_answer_deg": clean,
           "float_minus_exact_answer_deg": float(np.max(np.abs(reference - clean))),
           "saliency_body_share": P.mass_share(smap, body), "body_area_share": float(body.sum() / seen.sum()),
           "saliency_shirt_share": P.mass_share(smap, shirt), "shirt_area_share": float(shirt.sum() / seen.sum()),
           "saliency_total_deg_per_level": float(smap.sum()), "attack": {}}
    adversarial = {}
    for v, variant in enumerate(VARIANTS):
        mask = (seen if variant == "image" else shirt)[..., None].astype(np.float32)
        rng = np.random.default_rng([cfg.pixel_seed, k, r, v])
        a = P.attack(fns["step"], fns["forward"], confirm, x, mask, args, reference, cfg.epsilons, cfg.pgd_steps,
                     cfg.threshold_deg, rng)
        row["attack"][variant] = {
            "smallest_eps": a.smallest_eps, "change_deg": {str(e): c for e, c in a.change_deg.items()},
            "steps": a.steps, "adversarial_answer_deg": exact_answer(a.adversarial)[0],
            "changed_pixels": int(np.any(a.adversarial != img.image, axis=-1).sum()),
            "random_control_change_deg": P.random_change(confirm, x, mask, cfg.epsilons[-1], rng)}
        adversarial[variant] = a.adversarial
    return row, smap, adversarial


def _natural_changes(data: _Data, cfg: PixelsConfig) -> dict:
    """Per rule and level: the share of the split's games' test images whose answer moves by the
    threshold or more from the same pose's answer at ``same`` (no attack: the pools' own images)."""
    from eval.trials import MemoryMethod
    from oneshot.game import play

    out = {}
    g = data.games
    for name in RULES:
        head, options, _, config, _ = _rule_setup(name, data)
        pool = data.pools[head]
        method = MemoryMethod(config)

        def one(c, te, ts, feats=jnp.asarray(pool.features), lat=jnp.asarray(pool.latents)):
            return data.generator.g(play(feats, lat, te, ts, method, condition=c))  # (L, T, 10)

        poses = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(g.condition), jnp.asarray(g.teach), jnp.asarray(g.test)))
        change = np.asarray(P.pose_change(poses, poses[:, :1]))  # (G, L, T)
        out[name] = {lv: {"share_moved": float(np.mean(change[:, i] >= cfg.threshold_deg)),
                          "median_change_deg": float(np.median(change[:, i]))}
                     for i, lv in enumerate(pool.levels) if i > 0}
        out[name]["images"] = int(change[:, 0].size)
    return out


def _rate_intervals(eps: np.ndarray, conditions: np.ndarray, epsilons) -> dict:
    """{eps: {"lo", "hi"}}: the 95% two-stage cluster-bootstrap interval of the share of images
    fooled at each eps, the base condition (person x room) the unit (``eval.stats``); the share
    itself is the plain mean over images, as ``success_rate``. None with fewer than 2 conditions."""
    from eval.stats import cluster_bootstrap

    if len(np.unique(conditions)) < 2:
        return {str(e): None for e in epsilons}
    fooled = np.stack([(eps <= e).astype(np.float64) for e in epsilons])  # (E, N)
    r = cluster_bootstrap(fooled, conditions, seed=0)
    return {str(e): {"lo": float(lo), "hi": float(hi)} for e, lo, hi in zip(epsilons, r.lo, r.hi)}


def _summary(results: dict, cfg: PixelsConfig) -> dict:
    """Per rule: the saliency shares' medians, and per attack variant the success rate at each eps,
    the median smallest eps (the lower median, the smallest eps that fools at least half of the
    images; None where no eps tried does), the random control, and the answers' largest error
    against the true pose (over the moving joints), clean and attacked (the last perturbation
    confirmed: the success's, else the largest eps's)."""
    out = {}
    for name, rule in results["rules"].items():
        rows = rule["images"]
        conditions = np.array([r["condition"] for r in rows])
        s = {"images": len(rows)}
        for part in ("body", "shirt"):
            share = np.array([r[f"saliency_{part}_share"] for r in rows])
            area = np.array([r[f"{part}_area_share"] for r in rows])
            s[f"saliency_{part}_share_median"] = float(np.median(share))
            s[f"{part}_area_share_median"] = float(np.median(area))
            s[f"saliency_{part}_concentration_median"] = float(np.median(share / area))
        for v in VARIANTS:
            eps = np.array([np.inf if r["attack"][v]["smallest_eps"] is None else r["attack"][v]["smallest_eps"]
                            for r in rows])
            control = np.array([r["attack"][v]["random_control_change_deg"] for r in rows])
            median = float(np.sort(eps)[(len(eps) - 1) // 2])  # the lower median: fools at least half
            truth = np.array([r["true_pose_deg"] for r in rows])
            clean = np.array([r["clean_answer_deg"] for r in rows])
            attacked = np.array([r["attack"][v]["adversarial_answer_deg"] for r in rows])
            s[v] = {"success_rate": {str(e): float(np.mean(eps <= e)) for e in cfg.epsilons},
                    "success_rate_interval": _rate_intervals(eps, conditions, cfg.epsilons),
                    "largest_error_vs_truth_median_deg": {"clean": float(np.median(P.pose_change(clean, truth))),
                                                          "attacked": float(np.median(P.pose_change(attacked, truth)))},
                    "median_smallest_eps": median if np.isfinite(median) else None,
                    "random_control_median_deg": float(np.median(control)),
                    "random_control_share_moved": float(np.mean(control >= cfg.threshold_deg))}
        out[name] = s
    return out


