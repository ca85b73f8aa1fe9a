"""The project's default setup, named once: the feature head of F, the memory option set and the
nuisance directions removed from the keys, and the same for what cannot look at the empty room.
Both were chosen by the full benchmark (``oneshot benchmark``, the ``full`` spec) on its selection
conditions only, by the selection rule of ``eval.selection`` (the best candidate, or the simplest of
those shown to tie with it); the run is recorded in :data:`RECORD`, whose ``"default"`` and
``"default_whole_image"`` fields name the same (``tests/test_play.py`` reads them, so the names here
and the record cannot part silently). The README's section "The imitation game, measured" gives the
numbers.
- :data:`HEAD`: ``crop_pool8_relative``, a key of ``eval.views.CROP_HEADS``: the examiner's crop,
  found against the picture of the empty room (``eval.views.CROP``), and DINOv2's patch tokens of the
  crop mean-pooled on an 8x8 grid, each cell minus the crop's mean patch token.
- :data:`MEMORY`: ``cosine_t0.01``, a key of ``eval.trials.candidate_configs``: cosine similarity at
  temperature 0.01 (the simplest of the option sets that tie with the best on the selection games,
  centred cosine t = 0.05).
- :data:`NUISANCE`: the 8 nuisance directions of :data:`HEAD` that the benchmark's selection chose to
  remove (``eval.nuisance``; the benchmark's ``default_nuisance`` rows), shipped as a file, since the
  twenty-seventh session part of the live system's default (README, "Where it stands").
- :data:`WHOLE_IMAGE_HEAD` and :data:`WHOLE_IMAGE_MEMORY`: the same rule's choice among the whole
  image's heads (``eval.game.HEADS``) on the same selection games: ``pool4_relative`` (the patch
  tokens on a 4x4 grid minus their mean) with ``adaptive_cosine_m0.8_t0.05``. ``oneshot teach`` and ``answer``
  (folders of images, no picture of the empty room), the pixel-gradient study, the mirror study and
  the studies that reuse a default (gradients, protocol) take these.
The run recorded is version 6 of the benchmark (each selection game teaching its own 40 of 120
candidates; the colour crop's and the pose detector's heads in the pools and reported, but not
candidates for the default, as they need a picture of the person alone or the detector; the crop
view cut to its front person's colours, with a weak threshold against the room, and with an 8x8
head). Versions 2 to 5 (``docs/results/benchmark_v2`` ... ``benchmark_v5``) chose the whole image's
``pool4_relative`` with ``adaptive_cosine_m0.8_t0.05`` (version 5: +0.06 points [-0.91, +0.80] ahead
of the crop); version 1's run of the same pools (``docs/results/benchmark_colours``,
``docs/results/benchmark_pose``), whose 16 selection games of a condition all taught the same 40
pairs, chose ``crop_colours_pool4_relative`` with ``centred_cosine_t0.1``.
``oneshot play`` builds F and the memory from these names through ``eval.session``
(``extractor_config``, ``memory_config``; with a crop head it looks at the empty room first);
``oneshot demo`` reports its own selection on its fewer conditions (which need not agree); ``--head``
and ``--memory-config`` name others, :data:`PAPER` the paper's own rule (the CLS token, ``cls``, with
the dot product over d = n^(1/3), what every session used before these names existed).
"""

from __future__ import annotations

from pathlib import Path

HEAD = "crop_pool8_relative"
"""The default feature head (a name of ``eval.views.CROP_HEADS`` or ``eval.game.HEADS``)."""

MEMORY = "cosine_t0.01"
"""The default memory option set (a name of ``eval.trials.candidate_configs``)."""

NUISANCE = "crop_pool8_relative-r8"
"""The nuisance directions the live system removes from :data:`HEAD`'s keys and queries (a name of
``eval.nuisance.NAMES``): the full benchmark's 8 for this head, estimated on its validation conditions,
their number chosen on its selection conditions (the run's ``nuisance`` field; its test rows
``default_nuisance``). The project's default is :data:`HEAD` and :data:`MEMORY` with these removed."""

WHOLE_IMAGE_HEAD = "pool4_relative"
"""The default head on the whole image (a name of ``eval.game.HEADS``), for what has no empty room."""

WHOLE_IMAGE_MEMORY = "adaptive_cosine_m0.8_t0.05"
"""The memory option set chosen with :data:`WHOLE_IMAGE_HEAD`."""

PAPER = "paper"
"""The name of the paper's memory rule (``eval.trials.paper_config``): dot product, d = n^(1/3)."""

PAPER_HEAD = "cls"
"""The paper's feature head: the CLS token."""

RECORD = Path(__file__).resolve().parent.parent / "docs" / "results" / "benchmark_full" / "benchmark.json.gz"
"""The committed full benchmark run that chose :data:`HEAD` and :data:`MEMORY` (its ``"default"``) and
the whole image's (``"default_whole_image"``); gzipped JSON."""
