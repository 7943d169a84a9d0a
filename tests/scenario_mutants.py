"""Seeded mutants of the built-in scenario files: the mistakes of a new user and the damage of a
real machine, for the loader's fuzz test and ``benchmarks/loader_fuzz.py``.

:func:`mutants` yields ``(label, content)`` with content as bytes: one change to the data of a
built-in file (a leaf replaced by a bad value, a key removed, misspelt or duplicated, a list
shortened, lengthened or blown up, deep nesting), or to its text (truncated, bytes flipped,
re-encoded). :func:`special_files` gives the hand-made cases of the issue that found them.
"""

from __future__ import annotations

import json
import random
from importlib import resources

import yaml

BAD_VALUES = [
    float("nan"), float("inf"), float("-inf"), 0, -1, -1e-9, 1e300, 5e-324, "abc", "", None, True,
    [], {}, [1.0, 2.0], [1.0, 2.0, 3.0, 4.0], [[1, 2], [3, 4]], {"x": 1}, "auto", "urdf", 10**30,
]  # fmt: skip


def builtin_data(name: str) -> dict:
    text = (resources.files("coopmpc") / "scenarios" / f"{name}.yaml").read_text()
    return json.loads(json.dumps(yaml.safe_load(text)))  # anchors unshared


def _paths(node, path=()):
    yield path, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*path, i))


def _set(data, path, value):
    node = data
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value


def _dump(data) -> bytes:
    dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
    return yaml.dump(data, Dumper=dumper, sort_keys=False, allow_unicode=True).encode()


def mutate(data: dict, text: bytes, rng: random.Random) -> tuple[str, bytes]:
    """One seeded mutation of a scenario's data (or of its text)."""
    data = json.loads(json.dumps(data))
    paths = [p for p, _ in _paths(data) if p]
    kind = rng.choice(
        ["value", "value", "value", "drop", "typo", "shorten", "lengthen", "huge", "deep", "truncate",
         "flip", "encode", "duplicate"]
    )  # fmt: skip
    path = rng.choice(paths)
    where = ".".join(map(str, path))
    if kind == "value":
        value = rng.choice(BAD_VALUES)
        _set(data, path, value)
        return f"{where} = {value!r}"[:80], _dump(data)
    if kind == "drop":
        parent = data
        for k in path[:-1]:
            parent = parent[k]
        del parent[path[-1]]
        return f"{where} removed", _dump(data)
    if kind == "typo":
        dicts = [p for p in paths if isinstance(p[-1], str)]
        path = rng.choice(dicts)
        parent = data
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        i = rng.randrange(len(key))
        new = key[:i] + key[i + 1 :] if len(key) > 1 else key + "x"
        parent[new] = parent.pop(key)
        return f"{'.'.join(map(str, path))} misspelt {new!r}", _dump(data)
    lists = [p for p, v in _paths(data) if p and isinstance(v, list) and v]
    if kind in ("shorten", "lengthen", "huge") and lists:
        path = rng.choice(lists)
        node = data
        for k in path:
            node = node[k]
        if kind == "shorten":
            node.pop()
        elif kind == "lengthen":
            node.append(json.loads(json.dumps(node[-1])))
        else:
            node.extend([0.0] * rng.choice([10**4, 10**5, 3 * 10**5]))
        return f"{'.'.join(map(str, path))} {kind}", _dump(data)
    if kind == "deep":
        depth = rng.choice([50, 500, 5000])
        return f"{where} nested {depth} deep", text.replace(
            b"name:", b"name: " + b"[" * depth + b"]" * depth + b"\nx:", 1
        )
    if kind == "truncate":
        return "truncated", text[: rng.randrange(len(text))]
    if kind == "flip":
        raw = bytearray(text)
        for _ in range(rng.randint(1, 20)):
            raw[rng.randrange(len(raw))] = rng.randrange(256)
        return "bytes flipped", bytes(raw)
    if kind == "encode":
        return "UTF-16", text.decode().encode("utf-16")
    # duplicate: a top-level key written twice
    line = rng.choice([ln for ln in text.decode().splitlines() if ln and not ln.startswith((" ", "-", "#"))])
    return f"duplicate key {line.split(':')[0]}", text + b"\n" + line.encode() + b"\n"


def mutants(count: int, seed: int, names: tuple[str, ...]):
    """``count`` seeded mutants, spread over the built-in scenarios ``names``."""
    rng = random.Random(seed)
    sources = {n: (builtin_data(n), (resources.files("coopmpc") / "scenarios" / f"{n}.yaml").read_bytes())
               for n in names}  # fmt: skip
    for k in range(count):
        name = names[k % len(names)]
        label, content = mutate(*sources[name], rng)
        yield f"{name}: {label}", content


def special_files() -> list[tuple[str, bytes]]:
    """The hand-made cases: empty, binary, a list, deep brackets, huge lists, 50 agents, ..."""
    p1 = builtin_data("paper-1")
    many = json.loads(json.dumps(p1))
    many["agents"] = [dict(json.loads(json.dumps(p1["agents"][i % 2])), name=f"a{i}") for i in range(50)]
    h = json.loads(json.dumps(p1))
    h["controller"]["h"] = 5e-324
    bomb = "a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefgh", "bcdefghi", strict=True)
    )
    return [
        ("empty file", b""),
        ("binary", bytes(range(256)) * 4),
        ("a YAML list", b"- 1\n- 2\n"),
        ("5000 nested brackets", b"name: " + b"[" * 5000 + b"]" * 5000 + b"\n"),
        ("a list of 10^6 entries", b"name: x\nagents: [" + b"0, " * 10**6 + b"0]\n"),
        ("50 agents", _dump(many)),
        ("h = 5e-324", _dump(h)),
        ("an alias bomb", bomb.encode()),
        ("UTF-16", _dump(p1).decode().encode("utf-16")),
        ("a URDF that is /dev/null", _dump(_urdf_arm(p1, "/dev/null"))),
        ("a URDF that is not XML", _dump(_urdf_arm(p1, __file__))),
    ]


def _urdf_arm(data: dict, path: str) -> dict:
    data = json.loads(json.dumps(data))
    data["agents"][0]["arm"] = {"urdf": path, "root": "base", "tip": "tool"}
    return data
