"""learn.verdicts: a pass of learn check is remembered by the model's bytes, and only for those bytes."""

import dataclasses
import hashlib
import json
import logging
import os
import subprocess
import sys

import numpy as np
import pytest

from learn import fit, load_model, save_model, verdicts
from learn.data import synthetic_reach
from learn.modelfile import read_bounded
from learn.train import PRESETS
from serve.swap import SwapRefused, SwapSettings, load_servable

RECALLED = "passed these bytes before"


def _gate(path, caplog) -> bool:
    """Serve's gate on ``path``; True when it took a remembered pass instead of checking."""
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="serve.swap"):
        load_servable(path, SwapSettings())
    return any(RECALLED in r.getMessage() for r in caplog.records)


def test_learn_check_s_pass_lets_serve_skip_its_check_for_those_bytes_only(tmp_path, reach_model, monkeypatch,
                                                                           caplog):
    store = tmp_path / "verdicts"
    monkeypatch.setenv("LFD_PANDA_VERDICTS", str(store))
    path, _ = reach_model
    model = tmp_path / "reach.lfd"
    model.write_bytes(path.read_bytes())
    assert not _gate(model, caplog)                       # nothing remembered: the fast check runs ...
    assert verdicts.recall(model.read_bytes()).form == "fast"
    assert _gate(model, caplog)                           # ... and its pass is taken next time (a restart)

    other = tmp_path / "other.lfd"                         # the same model, one byte of its metadata changed
    raw = model.read_bytes()
    i = raw.index(b'"units"')
    other.write_bytes(raw[:i] + b'"Units"' + raw[i + 7:])
    assert verdicts.recall(other.read_bytes()) is None
    assert not _gate(other, caplog)

    for p in store.glob("*.json"):
        p.unlink()
    r = subprocess.run([sys.executable, "-m", "learn.cli", "check", str(model)], capture_output=True, text=True,
                       env={**os.environ, "LFD_PANDA_VERDICTS": str(store)})
    assert r.returncode == 0, r.stderr
    v = verdicts.recall(model.read_bytes())
    assert v.form == "full" and v.samples > 100_000 and v.model_sha256 == hashlib.sha256(raw).hexdigest()
    assert _gate(model, caplog)


def test_a_broken_or_foreign_entry_is_no_verdict(tmp_path, reach_model):
    raw = read_bounded(reach_model[0])
    verdicts.remember(raw, "fast", 12000, root=tmp_path)
    (entry,) = tmp_path.glob("*.json")
    assert verdicts.recall(raw, root=tmp_path).samples == 12000
    for text in ("", "{not json", json.dumps({"form": "full", "samples": 1, "model_sha256": "0" * 64}),
                 json.dumps({"form": "forged", "samples": 1, "model_sha256": verdicts.recall(raw, tmp_path).model_sha256}),
                 json.dumps([1, 2]), "x" * 100_000):
        entry.write_text(text)
        assert verdicts.recall(raw, root=tmp_path) is None, text[:60]
    entry.unlink()
    os.mkfifo(entry)                                       # a FIFO: refused unread, never waited on
    assert verdicts.recall(raw, root=tmp_path) is None
    entry.unlink()
    entry.mkdir()                                          # a directory where the entry should be
    assert verdicts.recall(raw, root=tmp_path) is None
    verdicts.remember(raw, "fast", 1, root=tmp_path)        # cannot write it: nothing remembered, no error
    with pytest.raises(ValueError, match="form"):
        verdicts.remember(raw, "slow", 1, root=tmp_path)


def test_a_model_that_fails_is_refused_every_time_and_never_remembered(tmp_path, monkeypatch):
    monkeypatch.setenv("LFD_PANDA_VERDICTS", str(tmp_path / "verdicts"))
    good = tmp_path / "good.lfd"
    save_model(good, fit(synthetic_reach(np.array([0.5, 0.0, 0.3])),
                         settings=dataclasses.replace(PRESETS["fast"], iterations=30, rollout_weight=0.0),
                         progress=False, evaluate=False))
    m = load_model(good)
    m.field.arrays["W"] *= 1e6                             # a proposal far beyond the demos' speed
    bad = tmp_path / "bad.lfd"
    save_model(bad, type(m)(kind=m.kind, field=type(m.field)(m.field.cfg, m.field.arrays), target_task=m.target_task,
                            scale=m.scale, frame=m.frame, metadata=m.metadata))
    for _ in range(2):
        with pytest.raises(SwapRefused, match="fails learn check"):
            load_servable(bad)
    assert verdicts.recall(bad.read_bytes()) is None and not list((tmp_path / "verdicts").glob("*.json"))
