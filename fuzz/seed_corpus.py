#!/usr/bin/env python3
"""Writes the seed inputs of the api_body fuzz target into fuzz/corpus/api_body/.

An input is one byte choosing the route (its index in checks/api_body.rs ROUTES) and the
request body. The seeds are valid bodies (from config/examples and the README) and, for each,
the mutations a fuzzer finds slowly by itself: every number replaced by edge values, every
field dropped or doubled in type, objects given as arrays, deep nesting, bad UTF-8. cargo-fuzz
grows the corpus from these (fuzz/README.md). Run from anywhere: python3 fuzz/seed_corpus.py
"""
import copy
import hashlib
import json
import os

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
OUT = os.path.join(HERE, "corpus", "api_body")

ROUTES = ["move", "home", "focus", "volume", "project", "lease", "renew", "camera", "sweeps", "cancel"]


def example(name):
    with open(os.path.join(ROOT, "config", "examples", name)) as f:
        return json.load(f)


VALID = {
    "move": [{"sensor_distance_mm": 160}, {"lens_tilt_deg": 1.5, "sensor_swing_deg": -0.5}, {}],
    "home": [{}, {"axes": ["lens_tilt", "sensor_distance"]}],
    "focus": [example("focus.json")],
    "volume": [example("volume.json")],
    "project": [example("project.json")],
    "lease": [{"holder": "acquisition-station-2", "ttl_s": 30}, {"holder": "x"}],
    "renew": [{"ttl_s": 10}, {}],
    "camera": [{"exposure_us": 2000, "gain_db": 0, "roi": {"x": 0, "y": 0, "width": 1280,
                "height": 1024}, "pixel_format": "mono16", "trigger": "software"}],
    "sweeps": [{"scan": {"axis": "sensor_distance", "start": 158, "stop": 162, "step": 1}},
               {"poses": [{"lens_tilt_deg": 0.5}, {"lens_tilt_deg": 1.0}], "format": "png"}],
    "cancel": [{}],
}

EDGES = [0, -1, 1e308, -1e308, 1e-320, 4294967296, -2147483649, 1e7 + 1, 0.5, "1", None, True,
         [], {}]


def paths(v, prefix=()):
    """Every (path, value) of the scalars in a JSON value."""
    if isinstance(v, dict):
        for k, x in v.items():
            yield from paths(x, prefix + (k,))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            yield from paths(x, prefix + (i,))
    else:
        yield prefix, v


def set_at(v, path, new):
    v = copy.deepcopy(v)
    if not path:
        return new
    cur = v
    for p in path[:-1]:
        cur = cur[p]
    cur[path[-1]] = new
    return v


def drop_at(v, path):
    v = copy.deepcopy(v)
    cur = v
    for p in path[:-1]:
        cur = cur[p]
    if isinstance(cur, dict):
        del cur[path[-1]]
    return v


def bodies(route):
    for valid in VALID[route]:
        yield json.dumps(valid).encode()
        for path, value in paths(valid):
            for e in EDGES:
                if e != value:
                    yield json.dumps(set_at(valid, path, e)).encode()
            if path and isinstance(path[-1], str):
                yield json.dumps(drop_at(valid, path)).encode()
        if isinstance(valid, dict):
            yield json.dumps(list(valid.values())).encode()  # positional form
            yield json.dumps(dict(valid, unknown_field=1)).encode()
    yield b""
    yield b"   "
    yield b"null"
    yield b"[1]"
    yield b'{"a":' * 200 + b"1" + b"}" * 200
    yield b'{"sensor_distance_mm": NaN}'
    yield b'{"holder": "\xff\xfe"}'
    yield b'{"lens_tilt_deg": 1} trailing'
    yield b'{"lens_tilt_deg": 1e999}'


def main():
    os.makedirs(OUT, exist_ok=True)
    for f in os.listdir(OUT):
        if f.startswith("seed-"):
            os.remove(os.path.join(OUT, f))
    n = 0
    for i, route in enumerate(ROUTES):
        seen = set()
        for body in bodies(route):
            if body in seen:
                continue
            seen.add(body)
            data = bytes([i]) + body
            name = "seed-%s-%s" % (route, hashlib.sha1(data).hexdigest()[:12])
            with open(os.path.join(OUT, name), "wb") as f:
                f.write(data)
            n += 1
    print(n, "seed inputs in", OUT)


if __name__ == "__main__":
    main()
