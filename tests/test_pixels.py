"""Gradients from pixels (``eval.pixels``, ``oneshot gradients --pixels``).

- The float preprocessing is the host's up to its rounding, and linear; the JAX heads are the host's.
- ``check_grads`` (float64, forward and reverse) through pixels -> preprocessing -> a tiny random ViT
  -> head -> attention memory -> VAE decoder G -> joint angles and hand positions, for the paper's
  rule and the default's. The project's Flax ViT computes in float32 only (its matrix products and
  LayerNorms are written for float32 and bfloat16), so the float64 chain runs the same tiny ViT
  written from the formulas in ``jax.numpy`` (its tokens checked against the Flax port's); the
  Flax port's own pixel gradient, the one the study takes, is then checked against that float64
  gradient within the float32 rounding bound.
- The attack finds the smallest eps of a toy whose answer is known in closed form, and never
  succeeds where the mask leaves it no pixel that matters; the saliency of a toy lies where it should.
- The command's bad input is a one-line error before any work.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from eval import pixels as P
from eval.session import memory_config
from oneshot import memory as M
from oneshot import vae
from oneshot.extractor import IMAGENET_STD, head
from oneshot.extractor.jax_vit import preprocess_batch, resize_matrix, vit_tokens
from oneshot.extractor.onnx_vit import read_vit
from robots.icub.kinematics import pose_points
from train import vae as T

from helpers import cli_error
from tiny_vit import write_tiny_vit

EPS64 = float(np.finfo(np.float64).eps)
EPS32 = float(np.finfo(np.float32).eps)
SIDE, H, W = 56, 60, 80  # the tiny ViT's input (8 x 8 patches of 7 px) and the camera image's size
WIDTH, DEPTH, HEADS, MLP = 32, 2, 2, 64
RULES = {"paper": ("cls", 0, False, "paper"), "default": ("pool4_relative", 4, True, "adaptive_cosine_m0.8_t0.05")}


def test_float_preprocessing_is_the_hosts_up_to_its_rounding():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 240, 320, 3), dtype=np.uint8)
    host = np.asarray(preprocess_batch(images, 224))  # bit for bit oneshot.extractor.preprocess
    ours = np.asarray(P.preprocess_float(images.astype(np.float32), 224))
    # the fixed-point arithmetic's rounding in grey levels, and ours (float32 sums of 4 products of
    # at most 255, twice), through 1/255 and the smallest std; plus the float32 normalisation on
    # both sides (a few roundings of values below 3)
    bound = (P.PREPROCESS_ROUNDING + 8 * 255 * EPS32) / 255.0 / float(IMAGENET_STD.min()) + 2 * 4 * EPS32 * 3.0
    assert np.abs(ours - host).max() <= bound
    assert np.abs(ours - host).max() > 1e-3  # it does round: the bound is not idle
    # linear in the pixels; pixels outside the centre crop never reach F
    seen = P.visible(240, 320, 224)
    # short side 240 -> 224: the width 320 -> 299, its centre 224 read from source columns
    # (37.5 .. 260.5) / (224 / 240) - 0.5 = 39.7 .. 278.6, so their taps 39 .. 279
    assert seen.all(axis=0).sum() == 241 and seen[:, 39:280].all() and not seen[:, :39].any() and not seen[:, 280:].any()
    g = jax.grad(lambda x: P.preprocess_float(x[None], 224).sum())(jnp.asarray(images[0], jnp.float32))
    np.testing.assert_array_equal(np.asarray(g).any(-1), seen)


@pytest.mark.parametrize("pool, relative", [(0, False), (4, True), (2, False), (3, True)])
def test_jax_heads_equal_the_hosts(pool, relative):
    tokens = np.random.default_rng(1).normal(size=(3, 1 + 64, 8)).astype(np.float32)
    want = head(tokens, pool, relative)
    got = np.asarray(P.jax_head(jnp.asarray(tokens), pool, relative))
    # float32 means of at most 64 values below 5 in two orders
    np.testing.assert_allclose(got, want, rtol=0, atol=2 * 64 * EPS32 * 5.0)


# ------------------------------------------------------------------------------------------------
# The chain in float64


def _reference_tokens(w: dict, pixels, resize):
    """The tiny ViT (``tiny_vit``'s DINOv2 style) written from the formulas in jax.numpy, in the
    pixels' dtype (as ``tiny_vit.reference`` writes it in NumPy)."""
    x = jnp.asarray(pixels)
    dt = x.dtype
    c = {k: jnp.asarray(v, dt) for k, v in w.items() if isinstance(v, np.ndarray)}
    p, g = w["patch"], x.shape[2] // w["patch"]
    blocks = x[:, :, : g * p, : g * p].reshape(len(x), 3, g, p, g, p).transpose(0, 2, 4, 1, 3, 5).reshape(len(x), g * g, -1)
    t = blocks @ c["conv"].reshape(WIDTH, -1).T + c["conv_bias"]
    r = jnp.asarray(resize(w["pos_grid"], g), dt)
    grid = jnp.einsum("ai,bj,ijd->abd", r, r, c["pos_patch"][0].reshape(w["pos_grid"], w["pos_grid"], WIDTH))
    t = jnp.concatenate([jnp.broadcast_to(c["cls"], (len(x), 1, WIDTH)), t], 1) + jnp.concatenate(
        [c["pos_cls"][0], grid.reshape(g * g, WIDTH)])

    def ln(y, q):
        m = y - y.mean(-1, keepdims=True)
        return m / jnp.sqrt((m * m).mean(-1, keepdims=True) + 1e-6) * jnp.asarray(q["scale"], dt) + jnp.asarray(q["bias"], dt)

    def dense(y, q):
        return y @ jnp.asarray(q["kernel"], dt) + jnp.asarray(q["bias"], dt)

    for b in w["blocks"]:
        h = ln(t, b["norm1"])
        q, k, v = (dense(h, b[n]).reshape(*h.shape[:2], HEADS, -1) for n in "qkv")
        a = jax.nn.softmax(jnp.einsum("bqhd,bkhd->bhqk", q, k) / jnp.sqrt(q.shape[-1]), axis=-1)
        o = jnp.einsum("bhqk,bkhd->bqhd", a, v).reshape(h.shape)
        t = t + dense(o, b["proj"]) * jnp.asarray(b["ls1"], dt)
        m = jax.nn.gelu(dense(ln(t, b["norm2"]), b["fc1"]), approximate=False)
        t = t + dense(m, b["fc2"]) * jnp.asarray(b["ls2"], dt)
    return ln(t, w["norm"])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny ViT's ONNX weights (float64), its spec and Flax parameters, a float64 and a float32 G."""
    path = tmp_path_factory.mktemp("tiny") / "tiny.onnx"
    w = write_tiny_vit(path, "dinov2", patch=7, width=WIDTH, depth=DEPTH, heads=HEADS, mlp=MLP, pos_grid=6)
    spec, params = read_vit(path)
    cfg = T.default_model_config()
    p32 = vae.init_params(cfg, jax.random.key(5))
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), p32)
    return {"w": w, "spec": spec, "params": params, "resize": lambda a, b: resize_matrix(a, b, spec.resize),
            "g64": functools.partial(vae.decode, cfg, p64), "g32": vae.make_generator(cfg, p32)}


def _images(seed: int, n: int) -> np.ndarray:
    """Smooth random camera images in grey levels (a few broad blobs of colour on a ramp)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:H, :W] / np.array([H, W])[:, None, None]
    out = []
    for _ in range(n):
        img = 60 + 120 * np.stack([xx, yy, 1 - xx], -1)
        for _ in range(4):
            cy, cx, s = rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.05, 0.2)
            img += rng.uniform(-60, 60, 3) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * s * s))[..., None]
        out.append(np.clip(img, 0, 255))
    return np.stack(out)


def _setup(tiny, rule: str, tokens, dtype, generator):
    """(answer of an image, the chain's other arguments) for a rule: a memory ACQUIREd from 6 pairs
    (the features of 6 other images, random latents), a session of 3 images, the studied one row 1."""
    _, pool, relative, options = RULES[rule]
    pipe = P.Pipeline(tokens, SIDE, pool, relative)
    others = jnp.asarray(_images(11, 8), dtype)
    feats = jax.jit(pipe.features)(None, others)
    latents = jnp.asarray(np.random.default_rng(12).normal(size=(6, 2)), dtype)
    cfg = dataclasses.replace(memory_config(1, feats.shape[-1], 2, options), dtype=jnp.dtype(dtype).name)
    memory = M.of_pairs(cfg, feats[:6], latents)
    return P.answer_fn(pipe, generator), (None, memory, feats[jnp.asarray([6, 6, 7])], jnp.asarray(1))  # row 1: the image's


def _outputs(pose):
    """The checked outputs: the 8 answered shoulder and elbow angles [deg] and both hands [mm]."""
    return jnp.concatenate([pose[jnp.asarray(P.SALIENCY_JOINTS)], 1000.0 * pose_points(pose)[:, 3].reshape(-1)])


def _fd_tolerance(f, x, h: float, roundings: int) -> float:
    """A bound on the error of check_grads' central difference (its tangent v: RandomState(0)'s first
    normal draw) for every output: Richardson's estimate of the truncation, |D(h) - D(2h)| / 3 (the
    h^2 term; the next one is O(h^4)), plus the rounding of f(x + h v) - f(x - h v), two float64
    evaluations of ``roundings`` roundings each of values up to |f|, over 2h; doubled, the
    estimate's own margin. Returns the per-output bound's largest value and the tangent's JVP."""
    v = np.random.RandomState(0).randn(*np.shape(x))
    d = [(np.asarray(f(x + s * v)) - np.asarray(f(x - s * v))) / (2 * s) for s in (h, 2 * h)]
    fx = np.abs(np.asarray(f(x)))
    bound = 2 * (np.abs(d[0] - d[1]) / 3 + 2 * roundings * EPS64 * fx / (2 * h))
    return bound, d[0]


def _chain_check(tiny, rule: str, wrong: float = 0.0, flax: bool = False) -> None:
    """check_grads of the float64 chain at a derived tolerance; ``wrong`` scales the pixels'
    tangent by 1 + wrong inside the chain (a gradient wrong by that factor, the value unchanged);
    ``flax``: F is the project's Flax port run in float64, not the ``jax.numpy`` reference."""

    @jax.custom_jvp
    def skew(x):
        return x

    skew.defjvp(lambda primals, tangents: (primals[0], (1.0 + wrong) * tangents[0]))
    with jax.enable_x64(True):
        if flax:
            params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tiny["params"])
            ref = functools.partial(vit_tokens, params, spec=tiny["spec"], dtype="float64")
        else:
            ref = functools.partial(_reference_tokens, tiny["w"], resize=tiny["resize"])
        answer, args = _setup(tiny, rule, lambda _, x: ref(x), jnp.float64, tiny["g64"])
        f = jax.jit(lambda x: _outputs(answer(skew(x), *args)))
        x = jnp.asarray(_images(3, 1)[0])
        # roundings on the path: the ViT's (tolerance.vit_bound's count), the preprocessing's 4 taps,
        # the memory's logit (n) and softmax (6 pairs), G's and the kinematics' (< 100 each)
        n = args[2].shape[-1]
        roundings = DEPTH * (3 * WIDTH + WIDTH // HEADS + 65 + MLP) + 4 + n + 6 + 200
        tol, jvp = _fd_tolerance(f, x, h=1e-2, roundings=roundings)
        m = tol.size
        cot = np.random.RandomState(0)
        cot.randn(*x.shape)
        c = cot.randn(m)  # check_vjp's cotangent: the next draw of the same generator
        atol = max(tol.max() / m, float(np.abs(c) @ tol))  # jvp: atol * m per output; vjp: one inner product
        assert np.abs(jvp).max() > 1e5 * tol.max()  # the check can see a relative error of 1e-5
        check_grads(f, (x,), order=1, modes=("fwd", "rev"), atol=atol, rtol=EPS64, eps=1e-2)


@pytest.mark.slow
@pytest.mark.parametrize("rule", list(RULES))
def test_check_grads_pixels_to_joints_through_a_tiny_vit(tiny, rule):
    _chain_check(tiny, rule)


@pytest.mark.slow
def test_check_grads_pixels_to_joints_through_the_flax_port_in_float64(tiny):
    """The same chain with F the project's own Flax ViT (``jax_vit``, dtype float64), under the
    default's rule (the paper's differs from it only after F, and the chain above checks both)."""
    _chain_check(tiny, "default", flax=True)


def test_the_flax_port_in_float64_is_the_float64_reference(tiny):
    """Its tokens against the ``jax.numpy`` reference, both float64 on the file's float32 weights:
    within the float64 rounding bound of tolerance.vit_bound's count (k roundings of the largest
    token, lambda sqrt(k) eps64), where one float32 rounding left inside would cost 1e-7."""
    x = P.preprocess_float(jnp.asarray(_images(5, 2)), SIDE)
    with jax.enable_x64(True):
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tiny["params"])
        got = np.asarray(vit_tokens(params, jnp.asarray(x, jnp.float64), tiny["spec"], dtype="float64"))
        w32 = jax.tree.map(lambda v: v.astype(np.float32).astype(np.float64) if isinstance(v, np.ndarray) else v,
                           tiny["w"])  # the weights as the ONNX file holds them, float32
        spec = tiny["spec"]  # the position grid resized with the scale the graph gives, as the port does
        want = np.asarray(_reference_tokens(w32, jnp.asarray(x, jnp.float64),
                                            resize=lambda a, b: resize_matrix(a, b, spec.resize, spec.resize_scale)))
    assert got.dtype == np.float64
    k = DEPTH * (3 * WIDTH + WIDTH // HEADS + 65 + MLP)
    assert np.abs(got - want).max() <= 2 * 6 * np.sqrt(k) * EPS64 * np.abs(want).max()


def test_check_grads_at_that_tolerance_fails_a_gradient_wrong_by_1e_4(tiny):
    with pytest.raises(AssertionError, match="JVP|VJP|tangent|cotangent"):
        _chain_check(tiny, "paper", wrong=1e-4)


def test_the_flax_vits_pixel_gradient_is_the_float64_one(tiny):
    """The gradient the study takes (float32, the project's Flax ViT) against the float64 chain's,
    under the default's rule (the paper's differs only after F; the float64 chain checks both)."""
    rule = "default"
    cot = np.random.default_rng(4).normal(size=14)
    x = _images(3, 1)[0]
    with jax.enable_x64(True):
        ref = functools.partial(_reference_tokens, tiny["w"], resize=tiny["resize"])
        answer, args = _setup(tiny, rule, lambda _, x: ref(x), jnp.float64, tiny["g64"])
        want = np.asarray(jax.jit(jax.grad(lambda y: _outputs(answer(y, *args)) @ jnp.asarray(cot)))(jnp.asarray(x)))
        toks64 = np.asarray(jax.jit(lambda y: ref(P.preprocess_float(y[None], SIDE)))(jnp.asarray(x)))
    flax = functools.partial(vit_tokens, spec=tiny["spec"])
    params = tiny["params"]
    toks32 = np.asarray(jax.jit(lambda y: flax(params, P.preprocess_float(y[None], SIDE)))(jnp.asarray(x, jnp.float32)))
    k = DEPTH * (3 * WIDTH + WIDTH // HEADS + 65 + MLP)
    assert np.abs(toks32 - toks64).max() <= 2 * 6 * np.sqrt(k) * EPS32 * np.abs(toks64).max()  # tolerance.vit_bound
    answer32, args32 = _setup(tiny, rule, lambda _, y: flax(params, y), jnp.float32, tiny["g32"])
    got = np.asarray(jax.jit(jax.grad(lambda y: _outputs(answer32(y, *args32)) @ jnp.asarray(cot, jnp.float32)))(
        jnp.asarray(x, jnp.float32)))
    # the backward pass walks the forward's path back (2 k roundings), through the memory and G
    # (their roundings are few against k): the probabilistic bound lam sqrt(2k) eps32 of the largest
    # gradient, each side's features and latents rounded in float32 (x2)
    bound = 2 * 6 * np.sqrt(2 * k + 1000) * EPS32 * np.abs(want).max()
    assert np.abs(got - want).max() <= bound, (np.abs(got - want).max(), bound)
    assert np.abs(want).max() > 1e3 * bound


# ------------------------------------------------------------------------------------------------
# The attack and the saliency on toys whose answers are known


def _toy(box: np.ndarray, gain_deg: np.ndarray, signs: np.ndarray):
    """An answer linear in the pixels of ``box``: pose = 30 + gain * mean over the box of
    signs * (pixel - 128); its largest change under |delta| <= eps on the box is max|gain| * eps,
    reached at delta = eps * signs."""
    w = jnp.asarray(box[..., None] * signs / box.sum() / 3, jnp.float32)

    def answer(image, *_):
        return 30.0 + jnp.asarray(gain_deg, jnp.float32) * jnp.sum(w * (image - 128.0))

    return answer


def _toy_attack(mask, epsilons=(1, 2, 4, 8), steps=4, gain=3.0):
    rng = np.random.default_rng(0)
    box = np.zeros((24, 32), bool)
    box[5:15, 8:20] = True
    signs = rng.choice([-1.0, 1.0], (24, 32, 3))
    gains = np.zeros(10)
    gains[[3, 8]] = [gain, -gain / 2]  # the elbows
    answer = _toy(box, gains, signs)
    image = rng.integers(20, 236, (24, 32, 3)).astype(np.float32)
    reference = np.asarray(answer(image))

    def confirm(u8):  # the exact pipeline here: the same toy on the uint8 image
        return float(P.pose_change(np.asarray(answer(u8.astype(np.float32))), reference))

    a = P.attack(P.objective_fn(answer), jax.jit(answer), confirm, image, mask(box)[..., None].astype(np.float32), (),
                 reference, epsilons, steps, 10.0, np.random.default_rng(1))
    return a, image, box, answer


def _toy_change_bound(image, box, gain: float) -> float:
    """The float32 rounding bound of a change of the toy's answer: two evaluations, each a sum of
    image.size terms plus the offset, at the probabilistic bound lambda sqrt(n) eps (lambda = 6, as
    ``tolerance.vit_bound``) relative to the offset plus the sum of |terms| (the pixels' distance
    from 128 grown by the largest eps, 8). A single box entry off its optimal sign moves the change
    by gain * 2 eps / (3 |box|), 0.033 deg here: far above this bound (about 0.01 deg)."""
    terms = gain * (np.abs(image[box] - 128.0) + 8).sum() / (3 * box.sum())
    return 2 * 6 * np.sqrt(image.size + 2) * EPS32 * (30.0 + terms)


def test_the_attack_finds_the_smallest_eps_of_a_known_answer():
    # max change = 3 deg x eps: 10 deg needs eps >= 3.34, so 4 of (1, 2, 4, 8), at 12 deg
    a, image, box, _ = _toy_attack(lambda box: box)
    assert a.smallest_eps == 4
    assert a.change_deg[1] <= 3.0 + 1e-4 and a.change_deg[2] <= 6.0 + 1e-4
    np.testing.assert_allclose(a.change_deg[4], 12.0, rtol=0, atol=_toy_change_bound(image, box, 3.0))  # the optimum, delta = 4 signs
    diff = a.adversarial.astype(int) - image.astype(int)
    assert np.abs(diff).max() <= 4 and not diff[~box].any()  # inside the ball and the mask
    assert np.all(np.abs(diff[box]) == 4)  # the optimum moves every entry of the box by eps, exactly
    # a gain too small for the largest eps: never fooled, and the best change is the optimum
    a, image, box, _ = _toy_attack(lambda box: box, gain=1.0)
    assert a.smallest_eps is None and set(a.change_deg) == {1, 2, 4, 8}
    np.testing.assert_allclose(a.change_deg[8], 8.0, rtol=0, atol=_toy_change_bound(image, box, 1.0))


def test_the_attack_never_succeeds_where_its_mask_holds_no_pixel_that_matters():
    a, image, *_ = _toy_attack(lambda box: ~box)
    assert a.smallest_eps is None and max(a.change_deg.values()) < 1e-3


def test_the_saliency_of_a_toy_lies_on_its_pixels():
    _, image, box, answer = _toy_attack(lambda box: box, epsilons=(1,), steps=1)
    smap = np.asarray(jax.jit(functools.partial(P.saliency, answer))(jnp.asarray(image)))
    assert P.mass_share(smap, box) == 1.0 and smap[box].min() > 0
    # per pixel: sqrt(sum over the joints and channels of (gain_j / (3 |box|))^2); each Jacobian entry
    # is w (rounded once to float32) times an exact gain, rounded: its square within 5 eps, their sum
    # over the J x 3 entries within (J x 3) eps more, half of that after the square root
    n = 3 * len(P.SALIENCY_JOINTS)
    np.testing.assert_allclose(smap[box], np.sqrt(3 * (3.0**2 + 1.5**2)) / (3 * box.sum()), rtol=(n + 5) * EPS32)


# ------------------------------------------------------------------------------------------------
# The command


@pytest.fixture
def no_work(monkeypatch):
    import eval.gradients
    import eval.pixels_run
    from tests.helpers import forbid_runs

    forbid_runs(monkeypatch, eval.pixels_run, eval.gradients)


@pytest.mark.parametrize("argv, said", [
    (["--pixels", "--epsilons", "0,2"], "--epsilons 0,2: expected growing grey levels in 1..255"),
    (["--pixels", "--epsilons", "4,2"], "--epsilons 4,2: expected growing grey levels in 1..255"),
    (["--pixels", "--epsilons", "2,300"], "--epsilons 2,300: expected growing grey levels in 1..255"),
    (["--pixels", "--images", "0"], "--images must be >= 1, got 0"),
    (["--pixels", "--pgd-steps", "0"], "--pgd-steps must be >= 1, got 0"),
    (["--pixels", "--threshold-deg", "-1"], "--threshold-deg must be in (0, 360) degrees, got -1"),
    (["--pixels", "--steps", "3"], "--steps: a setting of the gradient study, not of --pixels"),
    (["--pgd-steps", "3"], "--pgd-steps: a setting of --pixels; add --pixels"),
])
def test_bad_pixel_settings_are_one_line_errors_before_any_work(argv, said, capsys, no_work):
    line = cli_error(capsys, ["gradients", *argv])
    assert said in line, line


def test_a_split_that_is_not_one_is_refused_by_the_parser(capsys):
    from scripts.cli import build_parser

    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["gradients", "--pixels", "--split", "train"])
    assert e.value.code == 2 and "argument --split: invalid choice: 'train'" in capsys.readouterr().err


def test_pixels_out_is_checked_before_any_work(tmp_path, capsys, no_work):
    afile = tmp_path / "results"
    afile.write_text("x")
    line = cli_error(capsys, ["gradients", "--pixels", "--out", str(afile)])
    assert line.endswith(f"--out {afile}: is a file, expected a folder (new or existing) to write results into")
    (tmp_path / "out" / "saliency.png").mkdir(parents=True)
    line = cli_error(capsys, ["gradients", "--pixels", "--out", str(tmp_path / "out")])
    assert f"{tmp_path / 'out' / 'saliency.png'} is a folder, expected a file there" in line


@pytest.mark.slow
def test_pixels_quick_end_to_end(tmp_path):
    """``oneshot gradients --pixels --quick``: one held-out image of the quick demo, two steps at
    eps 8; what it writes holds together."""
    import json
    import subprocess
    import sys

    from tests import figcheck

    out = tmp_path / "px"
    proc = subprocess.run([sys.executable, "-m", "scripts.cli", "gradients", "--pixels", "--quick", "--quiet",
                           "--out", str(out)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "paper image 1/1" in proc.stdout and "default image 1/1" in proc.stdout
    r = json.loads((out / "pixels.json").read_text())
    assert r["run"]["settings"]["PixelsConfig"]["quick"] is True and r["split"] == "test"
    for name, rule in r["rules"].items():
        (row,) = rule["images"]
        # the image re-rendered as the pool rendered it, through the same onnxruntime F
        assert row["pool_feature_rel_diff"] <= 1e-5
        assert 0 < row["body_area_share"] < 1 and 0 < row["shirt_area_share"] < row["body_area_share"]
        assert 0 <= row["saliency_shirt_share"] <= row["saliency_body_share"] <= 1
        for v, a in row["attack"].items():
            assert set(a["change_deg"]) == {"8"} and a["steps"] <= 2
            fooled = a["change_deg"]["8"] >= 10.0
            assert (a["smallest_eps"] == 8) == fooled and r["summary"][name][v]["success_rate"]["8"] == float(fooled)
            moved = np.max(np.abs(np.subtract(a["adversarial_answer_deg"], row["clean_answer_deg"]))[[0, 1, 2, 3, 5, 6, 7, 8]])
            # both from the same uint8 image through the same pipeline in this run; they differ by the
            # float32 rounding of one subtraction (eps / 2), recomputed here in float64: 8 eps leaves
            # room for the pipeline's second call of the same image
            np.testing.assert_allclose(moved, a["change_deg"]["8"], rtol=8 * EPS32)
        assert rule["head"] == {"paper": "cls", "default": "pool4_relative"}[name]
    for lv in ("mild", "strong", "stranger", "crowd"):
        assert 0 <= r["natural_changes"]["paper"][lv]["share_moved"] <= 1
    for png in ("saliency.png", "adversarial.png"):
        figcheck.check_figure(out / png, min_hues=3)


def test_the_figures_are_readable(tmp_path, monkeypatch):
    """Both figures on synthetic results: no text over another, no legend over data, colour."""
    from eval import figures_pixels as FP
    from eval.pixels_run import PixelsConfig, _Image
    from tests import figcheck

    figs = figcheck.captured_figures(monkeypatch)
    rng = np.random.default_rng(0)
    cfg = PixelsConfig()
    img = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    body = np.zeros((240, 320), bool)
    body[40:220, 130:190] = True
    shirt = body & (np.arange(240)[:, None] < 120)
    images = [_Image(c, 0, 0, 3 + c, img, body, shirt) for c in range(2)]
    row = {"saliency_body_share": 0.4, "body_area_share": 0.12, "attack": {
        "image": {"smallest_eps": 1, "change_deg": {"1": 30.0}},
        "shirt": {"smallest_eps": None, "change_deg": {str(e): 2.0 * e / 8 for e in cfg.epsilons}}}}
    summary = {"images": 16, "saliency_body_share_median": 0.3, "body_area_share_median": 0.12, **{v: {"success_rate": {str(e): min(1.0, e / 8) for e in cfg.epsilons},
                                    "random_control_share_moved": 0.25} for v in ("image", "shirt")}}
    results = {"rules": {n: {"head": h, "memory_options": o, "images": [row, row]}
                         for n, h, o in (("paper", "cls", "paper"), ("default", "pool4_relative", "adaptive"))},
               "summary": {"paper": summary, "default": summary},
               "natural_changes": {n: {lv: {"share_moved": 0.5} for lv in ("mild", "strong", "stranger", "crowd")}
                                   for n in ("paper", "default")}}
    maps = {n: {"saliency": [rng.random((240, 320)) for _ in images]} for n in results["rules"]}
    FP.saliency_figure(images, maps, results, tmp_path / "s.png")
    adv = {n: {v: img for v in ("image", "shirt")} for n in results["rules"]}
    FP.adversarial_figure(results, cfg, img, adv, tmp_path / "a.png")
    for fig, path in zip(figs, ("s.png", "a.png")):
        assert not figcheck.overlapping_texts(fig), (path, figcheck.overlapping_texts(fig))
        assert not figcheck.hidden_by_legends(fig), (path, figcheck.hidden_by_legends(fig))
        figcheck.check_figure(tmp_path / path, min_hues=3)


def test_the_attacks_success_rates_carry_intervals_over_conditions():
    """The rate's interval resamples people x rooms: conditions fooled wholly or not at all leave it
    wide (the 24 images are 8 units, not 24), every image fooled gives [1, 1], and it is the
    cluster bootstrap of the per-image outcomes."""
    from eval.pixels_run import _rate_intervals
    from eval.stats import cluster_bootstrap

    conditions = np.repeat(np.arange(8), 3)
    split = np.where(conditions < 4, 1.0, np.inf)  # smallest eps fooling: 1/255 in half the conditions, never in the rest
    got = _rate_intervals(split, conditions, (1, 8))
    want = cluster_bootstrap((split <= 1).astype(float), conditions, seed=0)
    assert got["1"] == {"lo": float(want.lo), "hi": float(want.hi)} and got["1"] == got["8"]
    assert got["1"]["lo"] < 0.25 and got["1"]["hi"] > 0.75  # 4 of 8 units: a binomial over 24 images would give ~[0.3, 0.7]
    every = _rate_intervals(np.ones(24), conditions, (1,))["1"]  # means of thirds: a few float64 ulps off 1
    assert every == pytest.approx({"lo": 1.0, "hi": 1.0}, rel=0, abs=8 * np.finfo(np.float64).eps)
    assert _rate_intervals(np.ones(3), np.zeros(3, int), (1,)) == {"1": None}
