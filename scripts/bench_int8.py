"""F's int8 option on the CPU: images/s of onnxruntime on DINOv2-S/14 in float32 and in int8
(``ExtractorConfig(quantize="int8")``), the int8 features' distance from float32's, and the
intra-op thread count, all in one run so that the ratios share the machine's noise.

    python -m scripts.bench_int8 [--images 32] [--fidelity-images 64] [--repeats 3] [--batches 1,4,16]
        [--threads 1,2] [--recipes] [--out runs/bench/int8.json]
    python -m scripts.bench_int8 --nmae [--out runs/bench/int8_nmae.json]

``--nmae`` measures what int8 does to the demo's held-out NMAE8 instead (``nmae``: minutes).

The images are the simulated world's eye images (320x240) of the examiner on held-out (test-palette)
conditions at every level of change, poses drawn from the canonical ones and jittered. Timed is the
model alone: preprocessed pixels in, tokens out (``Extractor.run_blob``), ``--images`` images in calls
of each batch size of ``--batches``, float32 and int8 at each thread count of ``--threads`` (int8 runs
each image alone: a call of one image on every thread, a call of several that many images at a time,
one thread each; ``ExtractorConfig.quantize``); the configurations are interleaved within each of
``--repeats`` rounds. The table gives each one's median images/s over the rounds and its ratio to
float32 at the default thread count (all cores), the median of the per-round ratios. Loading is timed
apart: float32's session (with the cut's SHA-256 check), making the int8 model from the float one
into a fresh folder (``quantize_model``), and loading it from the model cache (made there on first use).

Also in the run: float32 and int8 on all cores with onnxruntime's intra-op spinning off; int8 run in
batches as float32 is (its images then share each activation's quantisation range: not the option),
and how far that moves an image's features; with ``--recipes``, other ways of quantising
(onnxruntime's default operator set, unsigned weights, a scale per matrix, no folding of the position
grid) and float32 with the grid folded, at the largest batch. Fidelity is measured on
``--fidelity-images`` images against float32 (batch 16, all cores): the cosine of the CLS and
pooled-relative (4x4) heads (min, median), the largest absolute difference over the largest absolute
feature of an image (max over images), and whether each image's nearest neighbour among the others
(cosine, pooled relative) is the same under both. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def render_images(n: int, seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """n eye images (n, 240, 320, 3) BGR of the examiner under held-out conditions, and each one's level."""
    from robots.examiner.conditions import LEVELS, perturb, sample_conditions
    from robots.scene import CANONICAL_POSES, World, WorldConfig

    rng = np.random.default_rng(seed)
    bases = sample_conditions("test", 8, seed=seed)
    poses = np.resize(CANONICAL_POSES, (n, 10)) + rng.uniform(-10, 10, (n, 10))
    images, levels = [], []
    with World(WorldConfig()) as world:
        for i in range(n):
            level = LEVELS[i % len(LEVELS)]
            cond = perturb(bases[(i // len(LEVELS)) % len(bases)], level, rng)
            images.append(world.render(poses[i : i + 1], cond)[0])
            levels.append(level)
    return np.stack(images), levels


def fidelity(ref_tokens: np.ndarray, tokens: np.ndarray) -> dict:
    """int8's features against float32's on the same images (see the module docstring)."""
    from oneshot.extractor import head

    out = {}
    for name, (pool, rel) in {"cls": (0, False), "pool4_relative": (4, True)}.items():
        a, b = head(ref_tokens, pool, rel).astype(np.float64), head(tokens, pool, rel).astype(np.float64)
        cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        rel_err = np.max(np.abs(a - b), 1) / np.max(np.abs(a), 1)
        out[name] = {"cosine_min": float(cos.min()), "cosine_median": float(np.median(cos)),
                     "max_rel_error": float(rel_err.max()), "median_rel_error": float(np.median(rel_err))}
    a, b = head(ref_tokens, 4, True), head(tokens, 4, True)

    def nearest(x):
        x = x / np.linalg.norm(x, axis=1, keepdims=True)
        s = x @ x.T
        np.fill_diagonal(s, -np.inf)
        return s.argmax(1)

    out["pool4_relative"]["same_nearest_neighbour"] = float(np.mean(nearest(a) == nearest(b)))
    t = np.abs(tokens.astype(np.float64) - ref_tokens) / np.abs(ref_tokens).max(axis=(1, 2), keepdims=True)
    out["tokens_max_rel_error"] = float(t.max())
    return out


def _session(path: Path, threads: int, spinning: bool):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class Batched:
    """A session run on whole batches, as float32 runs (``run_blob`` of an extractor without its
    int8 rule of one image at a time)."""

    def __init__(self, session, ex, batch: int):
        self.session, self.ex, self.config = session, ex, dataclasses.replace(ex.config, batch_size=batch)

    def run_blob(self, blob):
        b = self.config.batch_size
        return np.concatenate([self.session.run([self.ex.output_name], {self.ex.input_name: blob[i : i + b]})[0]
                               for i in range(0, blob.shape[0], b)])


def nmae(out, log=print) -> dict:
    """The demo's games (``eval.benchmark.DemoSpec``) with int8 features against float32's: the whole
    demo run twice (``eval.benchmark_run.measure``: pools, selection, held-out games), float32 from
    its cached pools and int8 from pools built with the int8 extractor (cached apart, its identity
    names them), then float32's default (head and memory, chosen on float32's selection conditions)
    replayed on both test pools on the same games, with the paired difference int8 - float32 of
    NMAE8 and its 95% cluster-bootstrap interval over the held-out conditions."""
    from eval import benchmark as B
    from eval import benchmark_run as R
    from eval import trials
    from eval.stats import level_table
    from oneshot import io
    from oneshot.extractor import load_extractor

    spec = B.DemoSpec().validate()
    t = time.perf_counter()
    m32 = R.measure(spec, progress=False, log=lambda x: log(f"[float32] {x}"))
    s32 = time.perf_counter() - t
    models = R.models

    def models_int8(spec, progress, log):
        said = []
        generator, _, natural = models(spec, progress, said.append)
        extractor = load_extractor(spec.extractor, quantize="int8")
        for line in said:  # the line naming float32's extractor names the int8 one instead
            log(f"extractor: {spec.extractor} int8 ({extractor.identity})" if line.startswith("extractor:") else line)
        return generator, extractor, natural

    R.models = models_int8
    try:
        t = time.perf_counter()
        m8 = R.measure(spec, progress=False, log=lambda x: log(f"[int8] {x}"))
        s8 = time.perf_counter() - t
    finally:
        R.models = models
    head = m32.head
    n = int(np.shape(m32.pools[head].features)[-1])
    method = {"default": trials.memory_method(dataclasses.replace(m32.config, key_dim=n))}
    paired = {}
    for kind in ("shown", "natural"):
        first = m32.pools[head]
        games = B.draw_games(first, kind, spec.teach_poses, spec.tests_per_game, spec.games_per_condition, spec.seed + 17)
        res = {name: trials.evaluate(games.on(m.pools[head]), method, list(spec.counts), m32.generator, taught=False,
                                     per_pose=("nmae8",))["novel"]["default"] for name, m in (("float32", m32), ("int8", m8))}
        levels, tested, c = first.levels, first.section(kind).levels, np.asarray(games.condition)
        idx = [levels.index(lv) for lv in tested]
        rows = {name: level_table(np.asarray(r["nmae8"])[-1][idx], tested, c, spec.seed) for name, r in res.items()}
        diff = R.paired_difference(res["int8"]["nmae8"], res["float32"]["nmae8"], c, levels, tested, spec.seed)
        paired[kind] = {"levels": list(tested), "games": int(len(c)), "conditions": int(len(np.unique(c))),
                        **rows, "int8_minus_float32": diff}
        log(f"\n{kind} test poses: float32's default ({head}/{m32.metrics['default']['memory']}) on both test pools, "
            f"{len(c)} games on {len(np.unique(c))} held-out conditions, {spec.counts[-1]} pairs; NMAE8 % [95% interval]")
        log(f"{'level':10s} {'float32':>22s} {'int8':>22s} {'int8 - float32':>24s}")
        for lv in list(tested) + ["all"]:
            cell = lambda r: f"{100 * r['mean']:5.2f} [{100 * r['lo']:5.2f}, {100 * r['hi']:5.2f}]"  # noqa: E731
            f, i, d = rows["float32"][lv], rows["int8"][lv], diff[lv]
            log(f"{lv:10s} {cell(f):>22s} {cell(i):>22s} "
                f"{100 * d['mean']:+6.2f} [{100 * d['lo']:+6.2f}, {100 * d['hi']:+6.2f}]")
    result = {
        "spec": spec.to_json(), "float32": {"identity": m32.metrics["extractor"]["identity"], "default": m32.metrics["default"],
                                            "timings": m32.metrics["timings"], "seconds": s32},
        "int8": {"identity": m8.metrics["extractor"]["identity"], "default": m8.metrics["default"],
                 "timings": m8.metrics["timings"], "seconds": s8, "extractor": m8.metrics["extractor"]},
        "paired": paired, "test_float32": m32.metrics["test"], "test_int8": m8.metrics["test"],
    }
    log(f"\nint8's own demo chose {m8.metrics['default']['head']}/{m8.metrics['default']['memory']} "
        f"(float32's: {head}/{m32.metrics['default']['memory']}); int8 run {s8:.0f} s (pools: render "
        f"{m8.metrics['timings']['render_s']:.0f} s, F {m8.metrics['timings']['features_s']:.0f} s), float32 run {s32:.0f} s")
    io.write_json(out, result)
    return result


def main(argv=None) -> None:
    from oneshot import io
    from oneshot.extractor import INT8_RECIPE, Extractor, load_extractor, quantize_model
    from scripts.benchutil import machine, print_table

    p = argparse.ArgumentParser(prog="python -m scripts.bench_int8", description=__doc__.splitlines()[0])
    p.add_argument("--images", type=int, default=32, help="images timed per configuration and batch size")
    p.add_argument("--fidelity-images", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batches", default="1,4,16")
    p.add_argument("--threads", default="1,2", help="intra-op thread counts (0: all cores, the default)")
    p.add_argument("--recipes", action="store_true", help="also time and measure other ways of quantising")
    p.add_argument("--nmae", action="store_true",
                   help="instead: the demo's NMAE8 with int8 features against float32's on the same games (minutes)")
    p.add_argument("--out", default=None, help="JSON (default: runs/bench/int8.json, with --nmae runs/bench/int8_nmae.json)")
    a = p.parse_args(argv)
    out = io.check_output_file(a.out or ("runs/bench/int8_nmae.json" if a.nmae else "runs/bench/int8.json"), "--out")
    if a.nmae:
        t = time.perf_counter()
        nmae(out)
        print(f"wrote {out} ({time.perf_counter() - t:.0f} s)")
        return
    batches = [int(x) for x in a.batches.split(",")]
    cores = len(os.sched_getaffinity(0))
    threads = sorted({int(x) or cores for x in a.threads.split(",")} | {cores})
    t_start = time.perf_counter()

    t = time.perf_counter()
    images, levels = render_images(max(a.images, a.fidelity_images))
    render_s = time.perf_counter() - t

    t = time.perf_counter()
    f32 = load_extractor("dinov2-s14")
    load = {"float32_s": time.perf_counter() - t}
    with tempfile.TemporaryDirectory() as tmp:  # making the int8 model, timed apart from the cache
        facts = quantize_model(f32.path, Path(tmp) / "int8.onnx")
    load["quantize_s"] = facts["seconds"]
    t = time.perf_counter()
    i8 = load_extractor("dinov2-s14", quantize="int8")  # made in the model cache on first use
    load["int8_s"] = time.perf_counter() - t
    t = time.perf_counter()
    load_extractor("dinov2-s14", quantize="int8")
    load["int8_cached_s"] = time.perf_counter() - t
    print(f"loading: float32 {load['float32_s']:.2f} s; making the int8 model {load['quantize_s']:.2f} s "
          f"(folded {facts['folded']}); int8 from the cache {load['int8_cached_s']:.2f} s "
          f"(this run's first int8 load {load['int8_s']:.2f} s)")

    blob = f32._blob(list(images[: a.images]))
    fblob = f32._blob(list(images[: a.fidelity_images]))

    def extractor(base, b, th):
        return Extractor(base.path, dataclasses.replace(base.config, batch_size=b, threads=th), base.spec, base.sha256)

    configs = {}  # (kind, threads, batch): extractor
    for th in threads:
        for b in batches:
            configs[("float32", th, b)] = extractor(f32, b, th)
            configs[("int8", th, b)] = extractor(i8, b, th)
    if cores >= 2:  # spinning off (waiting threads sleep instead of busy-waiting)
        for b in batches:
            for kind, base in (("float32", f32), ("int8", i8)):
                if kind == "int8" and b > 1:  # several images: one thread each, nothing spins
                    continue
                ex = extractor(base, b, cores)
                ex.session = _session(ex.session_path, cores, spinning=False)
                configs[(kind + " (no spinning)", cores, b)] = ex
        # int8 in batches: the images of a call share each activation's quantisation range (not the option)
        for b in batches[1:]:
            configs[("int8, batched (not the option)", cores, b)] = Batched(i8.session, i8, b)
    recipes, alt_paths = {}, {}
    tmpdir = tempfile.TemporaryDirectory()
    if a.recipes:
        alt = {
            "int8, onnxruntime's default operators (MatMul, Conv, Gather), scale per matrix, no folding":
                dataclasses.replace(INT8_RECIPE, op_types=("MatMul", "Conv", "Gather"), per_channel=False,
                                    fold_resize=False),
            "int8, unsigned weights (QUInt8)": dataclasses.replace(INT8_RECIPE, weight_type="QUInt8"),
            "int8, a scale per matrix": dataclasses.replace(INT8_RECIPE, per_channel=False),
            "int8, position grid not folded": dataclasses.replace(INT8_RECIPE, fold_resize=False),
        }
        for name, recipe in alt.items():
            path = Path(tmpdir.name) / f"r{len(alt_paths)}.onnx"
            quantize_model(f32.path, path, recipe)
            alt_paths[name] = path
            for b in sorted({min(batches), max(batches)}):
                ex = extractor(i8, b, cores)  # run as the option runs: image by image
                ex.session, ex.session_one_thread = _session(path, cores, True), _session(path, 1, True)
                configs[(name, cores, b)] = ex
            recipes[name] = ex
        # float32 with only the position grid folded: what the fold alone gives (not an option)
        import onnx

        from oneshot.extractor import fold_constant_resizes

        model = onnx.load(str(f32.path))
        fold_constant_resizes(model, (3, f32.input_size, f32.input_size))
        path = Path(tmpdir.name) / "float32_folded.onnx"
        onnx.save(model, str(path))
        for b in sorted({min(batches), max(batches)}):
            ex = extractor(f32, b, cores)
            ex.session = _session(path, cores, spinning=True)
            configs[("float32, position grid folded (not an option)", cores, b)] = ex

    for ex in configs.values():  # first runs apart (allocations, thread pools)
        ex.run_blob(blob[: ex.config.batch_size])
    seconds = {k: [] for k in configs}
    for _ in range(a.repeats):
        for k, ex in configs.items():
            t = time.perf_counter()
            ex.run_blob(blob)
            seconds[k].append(time.perf_counter() - t)
    n = blob.shape[0]
    rate = {k: [n / s for s in v] for k, v in seconds.items()}

    def ratio(k):
        base = ("float32", cores, k[2])
        return float(np.median(np.array(rate[k]) / np.array(rate[base])))

    # fidelity: every int8 configuration's tokens against float32's, batch 16, all cores
    ref = configs[("float32", cores, max(batches))].run_blob(fblob)
    fid = {"int8": fidelity(ref, configs[("int8", cores, max(batches))].run_blob(fblob))}
    for name, ex in recipes.items():
        fid[name] = fidelity(ref, ex.run_blob(fblob))
    folded_key = ("float32, position grid folded (not an option)", cores, max(batches))
    folded_err = fidelity(ref, configs[folded_key].run_blob(fblob))["tokens_max_rel_error"] if folded_key in configs else None
    if ("int8, batched (not the option)", cores, max(batches)) in configs:
        fid["int8, batched (not the option)"] = fidelity(ref, configs[("int8, batched (not the option)", cores,
                                                                         max(batches))].run_blob(fblob))
    # what batching would do to int8's features: an image alone against the same image in a batch of 16
    nb = min(16, fblob.shape[0])
    alone = configs[("int8", cores, max(batches))].run_blob(fblob[:nb])
    batch_effect = fidelity(alone, Batched(i8.session, i8, nb).run_blob(fblob[:nb]))
    f_same = fidelity(ref, configs[("float32", min(threads), max(batches))].run_blob(fblob))  # float32's own spread

    rows = []
    for k in configs:
        kind, th, b = k
        row = {"configuration": kind, "threads": th, "batch": b, "images/s": float(np.median(rate[k])),
               "range": f"{min(rate[k]):.1f}-{max(rate[k]):.1f}", f"ratio to float32 ({cores} threads)": ratio(k)}
        f = fid.get("int8" if kind == "int8" else kind)
        if f is not None:
            row["CLS cos min"] = f"{f['cls']['cosine_min']:.5f}"
            row["pool4-rel cos min"] = f"{f['pool4_relative']['cosine_min']:.5f}"
            row["max rel err"] = f"{max(f['cls']['max_rel_error'], f['pool4_relative']['max_rel_error']):.3g}"
        rows.append(row)
    load_avg = os.getloadavg()
    print(f"{n} eye images 320x240 per timing (model only, preprocessed), median of {a.repeats} interleaved "
          f"rounds; fidelity on {fblob.shape[0]} images; load average {load_avg[0]:.2f}")
    print_table(rows, ["configuration", "threads", "batch", "images/s", "range", f"ratio to float32 ({cores} threads)",
                       "CLS cos min", "pool4-rel cos min", "max rel err"])
    fi = fid["int8"]
    print(f"int8 against float32: CLS cosine min {fi['cls']['cosine_min']:.5f} median {fi['cls']['cosine_median']:.5f}; "
          f"pooled relative min {fi['pool4_relative']['cosine_min']:.5f} median {fi['pool4_relative']['cosine_median']:.5f}; "
          f"max |diff| / max |feature| {fi['cls']['max_rel_error']:.3g} (CLS), {fi['pool4_relative']['max_rel_error']:.3g} "
          f"(pooled relative), tokens {fi['tokens_max_rel_error']:.3g}; same nearest neighbour "
          f"{100 * fi['pool4_relative']['same_nearest_neighbour']:.0f}% (float32 at {min(threads)} against "
          f"{cores} threads: tokens {f_same['tokens_max_rel_error']:.2g})")
    be = batch_effect
    if folded_err is not None:
        print(f"float32 with the position grid folded against float32: tokens max rel error {folded_err:.2g}")
    print(f"int8 in a batch of {nb} against each image alone: CLS cosine min {be['cls']['cosine_min']:.5f}, pooled "
          f"relative min {be['pool4_relative']['cosine_min']:.5f}, max rel error {be['cls']['max_rel_error']:.3g} (CLS)")
    tmpdir.cleanup()
    io.write_json(out, {
        "machine": machine(), "load_average": load_avg, "images": n, "fidelity_images": int(fblob.shape[0]),
        "levels": levels[: fblob.shape[0]], "repeats": a.repeats, "render_s": render_s, "load": load,
        "folded": facts["folded"], "recipe": INT8_RECIPE.to_json(), "int8": i8.describe(),
        "rows": rows, "images_per_s": {" / ".join(map(str, k)): v for k, v in rate.items()},
        "fidelity": fid, "float32_threads_fidelity": f_same,
        "int8_batched_vs_alone": batch_effect, "float32_folded_tokens_max_rel_error": folded_err, "total_s": time.perf_counter() - t_start,
    })
    print(f"wrote {out} ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
