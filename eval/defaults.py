"""The project's default setup, named once: the feature head of F and the memory option set.

Both were chosen by the full benchmark (``oneshot benchmark``, the ``full`` spec) on its selection
conditions only, by the selection rule of ``eval.selection`` (the best candidate, or the simplest of
those shown to tie with it); the run is recorded in :data:`RECORD`, whose ``"default"`` field names
the same two (``tests/test_play.py`` reads it, so the names here and the record cannot part
silently). The README's section "The imitation game, measured" gives the numbers.

- :data:`HEAD`: ``pool4_relative``, a key of ``eval.game.HEADS``: DINOv2's patch tokens mean-pooled
  on a 4x4 grid, each cell minus the image's mean patch token.
- :data:`MEMORY`: ``adaptive_cosine_m0.8_t0.05``, a key of ``eval.trials.candidate_configs``: cosine
  similarity at temperature 0.05, keys centred on their mean, each query on the running mean of the
  queries seen (momentum 0.8 a query, starting at the keys' mean).

The run recorded is version 5 of the benchmark (each selection game teaching its own 40 of 120
candidates; the colour crop's and the pose detector's heads in the pools and reported, but not
candidates for the default: it is what every command runs, and they need a picture of the person
alone or the detector; the crop view cut to its front person's colours) with version 5's weak
threshold in the crop's difference with the empty room. Versions 5, 4 (``docs/results/benchmark_v4``)
and 3 (``docs/results/benchmark_v3``) chose the same two as version 2 (``docs/results/benchmark_v2``),
whose candidates included the colour crop; in version 5 the runner-up, the crop with centred
cosine t = 0.02, is +0.06 points [-0.91, +0.80] behind (version 4: +0.09). Version 1's run of
the same pools (``docs/results/benchmark_colours``, ``docs/results/benchmark_pose``), whose 16
selection games of a condition all taught the same 40 pairs, chose ``crop_colours_pool4_relative``
with ``centred_cosine_t0.1`` instead: a crop head, which needs the pictures of the empty room and of
the person alone. Version 2 chose this whole-image default again: it has the best mean, the colour
crop's best set (centred cosine, t = 0.02) is 0.0008 points behind and ties with it, and the
runner-up is +0.17 points [-0.11, +0.51] worse (README, "The selection rule").

``oneshot play``, ``teach`` and ``answer`` build F and the memory from these names through
``eval.session`` (``extractor_config``, ``memory_config``), and the gradient study and the offline
protocol take them through ``eval.selection.project_default``; ``oneshot demo`` reports its own
selection on its fewer conditions (which need not agree); ``--head`` and ``--memory-config`` name
others, :data:`PAPER` the paper's own rule (the CLS token, ``cls``, with the dot product over
d = n^(1/3), what every session used before these names existed).
"""

from __future__ import annotations

from pathlib import Path

HEAD = "pool4_relative"
"""The default feature head (a name of ``eval.game.HEADS``)."""

MEMORY = "adaptive_cosine_m0.8_t0.05"
"""The default memory option set (a name of ``eval.trials.candidate_configs``)."""

PAPER = "paper"
"""The name of the paper's memory rule (``eval.trials.paper_config``): dot product, d = n^(1/3)."""

PAPER_HEAD = "cls"
"""The paper's feature head: the CLS token."""

RECORD = Path(__file__).resolve().parent.parent / "docs" / "results" / "benchmark_full" / "benchmark.json.gz"
"""The committed full benchmark run that chose :data:`HEAD` and :data:`MEMORY` (its ``"default"``;
gzipped JSON)."""
