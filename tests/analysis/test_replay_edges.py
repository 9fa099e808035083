"""The replay page's data at its edges: a start step past the last decision opens the last
one, and critic rows of another width than the rollout's are cut or NaN-padded to K (the
page reads K values of each). Decoded with plain numpy, against the rows given."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from difftetris_cli.analysis import replay as RP

from .test_replay import synthetic_episode

RUN = {"run_id": "eval-x", "label": "edges", "config": json.dumps({"K": 6})}


@pytest.mark.parametrize("start,want", [(-3, 0), (0, 0), (4, 4), (6, 6), (7, 6), (8, 6),
                                        (10_000, 6)])
def test_the_start_step_is_clipped_to_the_decisions(start, want):
    decs = synthetic_episode(7, 6)
    payload = RP.replay_payload(RUN, None, decs, start=start)
    assert payload["n"] == 7 and payload["start"] == want


def critic_of(payload: dict) -> np.ndarray:
    raw = np.frombuffer(base64.b64decode(payload["critic"]), dtype="<f4")
    assert raw.size == payload["n"] * payload["K"]  # K values a decision, as the page reads
    return raw.reshape(payload["n"], payload["K"])


@pytest.mark.parametrize("width", [9, 6, 3])
def test_critic_rows_are_cut_or_padded_to_the_rollouts_width(width):
    k = 6
    decs = synthetic_episode(5, k)
    rng = np.random.default_rng(2)
    values = rng.normal(size=(5, width)).astype("<f4")
    for d, v in zip(decs, values, strict=True):
        d["dqn_values"] = v.tobytes()
    payload = RP.replay_payload(RUN, None, decs)
    assert payload["K"] == k
    got = critic_of(payload)
    shared = min(k, width)
    assert np.array_equal(got[:, :shared], values[:, :shared])
    assert np.isnan(got[:, shared:]).all()
    rollout = np.frombuffer(base64.b64decode(payload["rollout"]), dtype="<f4").reshape(5, k)
    want = np.stack([np.frombuffer(d["rollout_scores"], dtype="<f4") for d in decs])
    assert np.array_equal(rollout, want)
    RP.render_page(payload)  # NaN padding still renders (allow_nan=False applies to JSON)
