"""``oneshot gradients --quick`` end to end: it runs the study and what it measures holds up."""

import json
import subprocess
import sys

import cv2
import numpy as np


def test_gradients_quick_end_to_end(tmp_path):
    out = tmp_path / "grad"
    proc = subprocess.run([sys.executable, "-m", "scripts.cli", "gradients", "--quick", "--quiet", "--out", str(out)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads((out / "gradients.json").read_text())
    for name in ("paper", "default"):
        st = r["studies"][name]
        t = st["temperature"]["losses"]["joint"]
        loss = np.asarray(t["train_loss"])
        assert np.all(np.isfinite(loss)) and loss.shape == (2, 25)
        p = st["projection"]
        for part in ("raw", "nuisance", "learned"):
            assert 0.0 < p[part]["all"]["mean"] < 0.5
    infl = r["influence"]
    # measured: the gradient ranks the pairs better than chance
    assert infl["p_lower_removing_most_harmful"] > infl["p_lower_removing_random"]
    assert infl["spearman_predicted_vs_actual"] > 0.2
    for name in ("temperature.png", "projection.png", "influence.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.std() > 10
