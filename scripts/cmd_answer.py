"""``oneshot answer memory.npz IMAGES_OR_VIDEO --out answers.csv [--render DIR]``: a memory's answers
to images, offline: the joint angles per frame (``eval.offline``), with the F, head, memory options
and G the memory was taught with (its record, ``eval.session.recorded_setup``)."""

from __future__ import annotations

import argparse
import dataclasses

from eval.session import PERCEPTIONS
from scripts import settings
from scripts.cmd_teach import GeneratorSettings


@dataclasses.dataclass(frozen=True)
class AnswerConfig(GeneratorSettings):
    """The settings of ``oneshot answer``.

    Attributes:
      extractor: F for a memory that does not record its own: dino or pixels (none: the memory's
        record, else dino as oneshot play); one that contradicts the record is refused.
      head: F's feature head for a memory that does not record its own (none: the memory's record,
        else the CLS token of a memory of the paper's options); one that contradicts the record is refused.
      memory_config: the memory option set of a memory that does not record its own (none: the
        memory's record, else the paper's); it must be that of the memory's config, and one that
        contradicts the record is refused.
    """

    extractor: str | None = dataclasses.field(default=None, metadata={"choices": PERCEPTIONS})
    head: str | None = dataclasses.field(default=None, metadata={"metavar": "NAME"})
    memory_config: str | None = dataclasses.field(default=None, metadata={"metavar": "NAME"})


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "answer", help="a memory's answers to images or a video: joint angles per frame (a CSV)",
        description="Answer every frame (a folder's images in name order, or a video's frames) with a taught "
                    "memory, one USE step a frame as the live system does, through the F (and its head), the memory "
                    "options and the G the memory records. Writes a CSV: frame, image, the 10 joint angles [deg], latent_0, latent_1, "
                    "top_pair, top_weight.")
    p.add_argument("memory", metavar="memory.npz", help="a memory saved by play, teach or memory merge")
    p.add_argument("images", metavar="IMAGES_OR_VIDEO", help="a folder of images (name order) or a video file")
    p.add_argument("--out", required=True, metavar="answers.csv",
                   help="the answers CSV; one already there is kept as answers.N.csv (required)")
    p.add_argument("--render", default=None, metavar="DIR",
                   help="also write one picture per frame there, the frame | the answered pose drawn "
                        "(answer_00000.png, ...) (default: none)")
    p.add_argument("--judge", action="store_true",
                   help="also score each answer with no ground truth: BlazePose finds the person's arms, and the "
                        "answer is scored by the mean angle [deg] between their directions and those it asks of "
                        "the person (a judge_deg column; needs the pose extra; default: off)")
    p.add_argument("--empty", default=None, metavar="IMAGE",
                   help="with --judge: a picture of the empty room, to find the person from the difference with "
                        "it (default: BlazePose's own person detector)")
    settings.add_quick(p, "the quick dataset's VAE as G, for a memory that records none")
    settings.add_fields(p, AnswerConfig)
    p.set_defaults(func=run)


def _setup(args, cfg: AnswerConfig, saved):
    """(F, G, option set) of the memory: its records, else the options; an option against the
    record is refused (the head and the option set before F or G loads)."""
    from eval import session
    from eval.game import ensure_dataset, ensure_generator
    from oneshot.errors import InputError
    from scripts.cmd_play import PlayConfig

    path, meta = saved.path, saved.meta
    head, options = session.recorded_setup(path, saved.memory, meta, cfg.head, cfg.memory_config)
    if session.is_crop_head(head):
        raise InputError(f"{path}: field 'meta.features.head' is {head!r}, a head on the examiner's crop, which needs "
                         "the empty room (oneshot play looks at it first); expected a memory of a head on the whole "
                         "image for oneshot answer")
    recorded = ((meta or {}).get("features") or {}).get("name")
    if recorded is not None and recorded not in PERCEPTIONS:
        raise InputError(f"{path}: field 'meta.features.name' is {recorded!r}; expected one of {', '.join(PERCEPTIONS)}")
    if cfg.extractor is not None and recorded is not None and cfg.extractor != recorded:
        raise InputError(f"--extractor {cfg.extractor}: {path} was taught with F {recorded!r} (field "
                         "'meta.features.name'); expected that or no option")
    perception = session.load_perception(cfg.extractor or recorded or PlayConfig.extractor, head)
    given = getattr(args, settings.GIVEN, set())
    step, samples = session.generator_settings(path, meta, cfg.dataset_step_mm, cfg.dataset_samples, given)
    dataset, _ = ensure_dataset(progress=False, step_mm=step, samples=samples)
    generator, _ = ensure_generator(dataset, progress=False)
    return perception, generator, options


def _judge_inputs(args):
    """The empty room's picture for ``--judge`` (or None), with the pose model and its runtime
    checked: every problem said before any work."""
    from oneshot.errors import InputError

    if args.empty is not None and not args.judge:
        raise InputError("--empty: only used with --judge; expected --judge too or no --empty")
    if not args.judge:
        return None
    from oneshot.pose.model import check

    check()
    if args.empty is None:
        return None
    from eval.look import read_empty

    return read_empty(args.empty)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from eval import defaults, offline, session
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir, check_output_file, write_keeping_previous

    cfg = settings.from_args(AnswerConfig, args)
    session.check_setup(cfg.head or defaults.WHOLE_IMAGE_HEAD, cfg.memory_config or defaults.WHOLE_IMAGE_MEMORY,
                        crop=False)  # at once
    out = check_output_file(args.out, "--out")
    render = None
    if args.render is not None:
        render = check_output_dir(args.render, "--render")
        if render.is_dir() and any(render.glob("answer_*.png")):
            raise InputError(f"--render {render}: holds answer_*.png pictures of an earlier run; expected a folder "
                             "without them (nothing is overwritten)")
    empty = _judge_inputs(args)
    saved = session.SavedMemory.open(args.memory)
    images = offline.open_images(args.images)
    if int(saved.memory.count) == 0:
        raise InputError(f"{saved.path}: the memory holds no pairs; expected a taught memory")
    perception, generator, options = _setup(args, cfg, saved)
    session.check_features(saved.path, saved.memory, saved.meta, perception)
    session.check_generator(saved.path, saved.memory, saved.meta, generator)
    answers = offline.answer(saved.memory, images, perception, generator)
    if args.judge:
        from eval.judge import judge_answers, summary_line

        answers = dataclasses.replace(answers, judge=judge_answers(images, answers.poses, empty))
        print(summary_line(answers.judge))
    previous = write_keeping_previous(out, lambda path: offline.write_answers(path, answers))
    if previous is not None:
        print(f"answer: kept the answers that were at {out} as {previous}")
    print(f"answer: wrote {out}: {len(answers.names)} frames answered by {saved.path} ({int(saved.memory.count)} "
          f"pairs; F {session.describe_features(perception.record)}, memory options {options}, "
          f"G {Path(generator.folder).name})")
    if render is not None:
        pictures = offline.render_answers(images, answers, render)
        print(f"answer: wrote {len(pictures)} pictures (the frame | the answered pose) into {render}")
    return 0
