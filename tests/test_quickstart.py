"""examples/quickstart.py: the losses and the verifier in a plain loop; the alignment loss must go down."""

from __future__ import annotations

import quickstart


def test_quickstart_loss_goes_down(one_thread, capsys):
    history = quickstart.main(["--steps", "25"])
    assert len(history) == 25
    assert history[-1] < 0.5 * history[0]
    assert "confidence per image" in capsys.readouterr().out
