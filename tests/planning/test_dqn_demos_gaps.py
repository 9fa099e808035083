"""``demo_transitions`` on a dataset with a window missing mid-episode (a variant that
drops steps): a step is paired only with the window of the very next step of its episode,
found here by (episode, step) in a dict; the step before the gap is left out, and nothing
is refused."""

from __future__ import annotations

import numpy as np
import pytest

from difftetris_cli.game import engine as T
from difftetris_cli.game.dataset import load_dataset
from difftetris_cli.game.training import demo_transitions


@pytest.mark.parametrize("dropped", [[5], [3, 9], [4, 5]], ids=str)
def test_a_window_dropped_mid_episode_leaves_its_step_before_out(dataset, dropped):
    arrays, _ = load_dataset(str(dataset))
    episode0 = np.flatnonzero(arrays["episode"] == arrays["episode"][0])
    steps = arrays["step"][episode0]
    gone = episode0[np.isin(steps, dropped)]
    assert len(gone) == len(dropped) and max(steps) > max(dropped) + 1
    keep = np.setdiff1d(np.arange(len(arrays["step"])), gone)
    gappy = {k: v[keep] for k, v in arrays.items()}
    by_step = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(gappy["episode"],
                                                                  gappy["step"], strict=True))}
    kept = [i for i in range(len(keep))
            if (int(gappy["episode"][i]), int(gappy["step"][i]) + 1) in by_step]
    d = demo_transitions(gappy)
    assert not d["terminal"].any()  # no game over in these short episodes
    before_gaps = {s - 1 for s in dropped} - set(dropped)
    episodes = len(set(gappy["episode"].tolist()))  # each ends at its cap: one step out
    assert len(d["action"]) == len(kept) == len(keep) - len(before_gaps) - episodes
    rows = T.pack_rows(gappy["boards"])
    for j, i in enumerate(kept):
        nxt = by_step[(int(gappy["episode"][i]), int(gappy["step"][i]) + 1)]
        assert d["rows"][j].tolist() == rows[i].tolist()
        assert d["next_rows"][j].tolist() == rows[nxt].tolist()
        assert d["next_piece"][j] == gappy["pieces"][nxt]
        assert d["next_next_piece"][j] == gappy["next_pieces"][nxt]
