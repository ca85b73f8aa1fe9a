"""``oneshot memory show FILE [--out sheet.png]`` and ``oneshot memory merge A B --out C``: saved
memories as files a person handles (``eval.memory_report``, ``oneshot.memory.merge``)."""

from __future__ import annotations

import argparse

from scripts import settings
from scripts.cmd_teach import GeneratorSettings


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("memory", help="look at a saved memory (show) or merge two (merge)",
                       description="Saved memories (memory.npz of play, teach or merge): show one, or merge two.")
    actions = p.add_subparsers(dest="memory_action", metavar="ACTION", help="show or merge")
    s = actions.add_parser(
        "show", help="size, config, key statistics and the poses taught; a contact sheet with --out",
        description="Print a memory's size (pairs / capacity), config, the F and G it records, statistics of "
                    "its keys (norms, cosines, the weight a key gives its own pair, leave-one-out error) and "
                    "the poses taught (each stored latent and G of it, in degrees).")
    s.add_argument("file", metavar="FILE", help="the memory file (.npz)")
    s.add_argument("--out", default=None, metavar="SHEET.png",
                   help="also draw the poses taught, one captioned picture each, into this PNG (default: none)")
    settings.add_quick(s, "the quick dataset's VAE as G, for a memory that records none")
    settings.add_fields(s, GeneratorSettings)
    s.set_defaults(func=run_show)
    m = actions.add_parser(
        "merge", help="one memory of the pairs of A then those of B",
        description="Merge two memories of the same config (all fields but the capacity) and, where they record "
                    "them, the same F and G: the pairs of A, oldest first, then those of B. Refused otherwise, "
                    "naming both files and the field that differs.")
    m.add_argument("a", metavar="A", help="the first memory file; its pairs come first")
    m.add_argument("b", metavar="B", help="the second memory file")
    m.add_argument("--out", required=True, metavar="C.npz",
                   help="the merged memory; a file already there is kept as C.N.npz (required)")
    m.add_argument("--capacity", type=int, default=None, metavar="N",
                   help="the merged memory's capacity (default: none, the larger of A's and B's capacities and "
                        "their pairs together)")
    m.set_defaults(func=run_merge)
    p.set_defaults(func=lambda args: p.print_help() or 2)


def run_show(args: argparse.Namespace) -> int:
    from eval import memory_report as R
    from eval import session
    from eval.game import ensure_dataset, ensure_generator
    from oneshot.io import check_output_file, write_keeping_previous, write_png

    cfg = settings.from_args(GeneratorSettings, args)
    sheet = check_output_file(args.out, "--out") if args.out else None
    held = session.SavedMemory.open(args.file)
    memory, meta = held.memory, held.meta
    given = getattr(args, settings.GIVEN, set())
    step, samples = session.generator_settings(held.path, meta, cfg.dataset_step_mm, cfg.dataset_samples, given)
    dataset, _ = ensure_dataset(progress=False, step_mm=step, samples=samples)
    generator, _ = ensure_generator(dataset, progress=False)
    session.check_generator(held.path, memory, meta, generator)
    stats, loo = R.key_statistics(memory), R.leave_one_out(memory, generator)
    latents, poses = R.poses_taught(memory, generator)
    print("\n".join(R.report_lines(held.path, memory, meta, generator, stats, loo)))
    print("\n".join(R.pose_table(latents, poses)))
    if sheet is not None:
        count = len(poses)
        drawn = f" (the first {R.MAX_TILES} drawn)" if count > R.MAX_TILES else ""
        title = f"taught poses of {held.path}: {count} / {memory.config.capacity} pairs{drawn}"
        picture = R.contact_sheet(latents, poses, title)
        previous = write_keeping_previous(sheet, lambda path: write_png(path, picture))
        kept = f"; the picture that was there is kept as {previous}" if previous else ""
        print(f"memory show: wrote {sheet} ({min(count, R.MAX_TILES)} poses drawn){kept}")
    return 0


def _check_records(a, b) -> None:
    """InputError naming both files when their records of F or G differ."""
    from oneshot.errors import InputError

    for field, key in (("features", "identity"), ("generator", "folder")):
        x, y = ((r.meta or {}).get(field) or {} for r in (a, b))
        if key in x and key in y and x[key] != y[key]:
            raise InputError(f"memory merge: field 'meta.{field}.{key}' is {x[key]!r} in {a.path} and {y[key]!r} in "
                             f"{b.path}; expected the same (the pairs of one mean nothing to the other's F and G)")


def run_merge(args: argparse.Namespace) -> int:
    from oneshot import memory as M
    from oneshot.errors import InputError
    from eval import session
    from oneshot.io import check_output_file, write_keeping_previous

    out = check_output_file(args.out, "--out")
    if args.capacity is not None and args.capacity < 1:
        raise InputError(f"--capacity {args.capacity}: expected a positive number of slots")
    a, b = session.SavedMemory.open(args.a), session.SavedMemory.open(args.b)
    for name, x, y in M.differences(a.memory.config, b.memory.config)[:1]:
        raise InputError(f"memory merge: memory config field {name!r} is {x!r} in {a.path} and {y!r} in {b.path}; "
                         "expected the same")
    _check_records(a, b)
    try:
        merged = M.merge(a.memory, b.memory, args.capacity)
    except InputError as e:
        raise InputError(f"{a.path}, {b.path}: {e}") from None
    # what the pairs mean (F, the memory options, G) carries over; where one file's pairs came from does not
    meta = {k: v for k, v in (a.meta or b.meta or {}).items()
            if k in ("format", "features", "memory_options", "generator")}
    meta["merged_from"] = [str(a.path), str(b.path)]
    for r in (a, b):
        if r.meta is None:
            print(f"memory merge: {r.path} records no F or G; taken to be those of the other file")
    previous = write_keeping_previous(out, lambda path: M.save(path, merged, meta))
    if previous is not None:
        print(f"memory merge: kept the file that was at {out} as {previous}")
    print(f"memory merge: wrote {out}: {int(merged.count)} / {merged.config.capacity} pairs "
          f"({int(a.memory.count)} of {a.path}, then {int(b.memory.count)} of {b.path})")
    return 0
