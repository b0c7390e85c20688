"""The worked examples in docs/devices.md are test vectors: every ```vector block there is
parsed, its bytes fed to the named device's parser (one byte at a time and whole), and its
``expect`` fields checked. So the page cannot drift from the code."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import numpy as np
import pytest

from avatar_server.devices import fastrak, flock, hydra, liberty

DOC = Path(__file__).resolve().parent.parent / "docs" / "devices.md"
PARSERS = {
    "fastrak": (fastrak.FastrakParser, fastrak.FastrakConfig),
    "flock": (flock.FlockParser, flock.FlockConfig),
    "liberty": (liberty.LibertyParser, liberty.LibertyConfig),
}


def load_vectors() -> list[dict]:
    out = []
    for block in re.findall(r"```vector\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S):
        fields: dict[str, str] = {}
        key = None
        for line in block.splitlines():
            m = re.match(r"(\w+): ?(.*)", line)
            if m:
                key = m.group(1)
                fields[key] = m.group(2)
            elif key:
                fields[key] += " " + line.strip()
        v = {"name": fields["name"].strip(), "device": fields["device"].strip(),
             "config": json.loads(fields.get("config", "{}")), "expect": json.loads(fields["expect"])}
        v["data"] = bytes.fromhex(fields["hex"]) if "hex" in fields else ast.literal_eval(fields["ascii"]).encode()
        out.append(v)
    return out


VECTORS = load_vectors()


def test_the_page_has_a_vector_per_device_example():
    names = {v["name"] for v in VECTORS}
    assert len(VECTORS) >= 8 and {v["device"] for v in VECTORS} == {"fastrak", "flock", "liberty", "hydra"}
    assert len(names) == len(VECTORS)


def _check(obj, expect):
    for key, want in expect.items():
        got = getattr(obj, key)
        if isinstance(want, list):
            np.testing.assert_allclose(np.asarray(got, float), want, atol=1e-6, err_msg=key)
        else:
            assert got == pytest.approx(want, abs=1e-6), key


@pytest.mark.parametrize("vector", VECTORS, ids=[v["name"] for v in VECTORS])
def test_vector(vector):
    data, expect = vector["data"], dict(vector["expect"])
    if vector["device"] == "hydra":
        rep = hydra.HydraParser().parse(data, 0.0)
        assert rep is not None and rep.sequence == expect.pop("sequence")
        _check(rep.controllers[0], expect["left"])
        _check(rep.controllers[1], expect["right"])
        return
    parser_cls, config_cls = PARSERS[vector["device"]]
    config = config_cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in vector["config"].items()})
    whole = parser_cls(config).feed(data, 1.0)
    p = parser_cls(config)
    bytewise = [r for k in range(len(data)) for r in p.feed(data[k:k + 1], 1.0 + k)]
    assert len(whole) == len(bytewise) == 1
    assert bytewise[0].t_s == 1.0
    _check(whole[0], expect)
    _check(bytewise[0], expect)
