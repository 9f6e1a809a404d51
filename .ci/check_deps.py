#!/usr/bin/env python3
"""Fails when a workspace crate depends on a crate of a higher layer.

Layers, bottom up: the time base rt/clock and shm_types (0), rt (1), services/* (2), tools/* (3),
benches and tests (4).
A crate may depend on crates of its own layer or below, never above: the folder picture in
the README stays true.
"""
import json
import os
import subprocess
import sys

meta = json.loads(
    subprocess.check_output(
        ["cargo", "metadata", "--no-deps", "--format-version", "1", "--offline"]
    )
)
root = meta["workspace_root"]


def layer(manifest_path):
    rel = os.path.relpath(os.path.dirname(manifest_path), root)
    if rel == os.path.join("rt", "clock"):
        return 0  # apf-clock: the one time base, below everything
    top = rel.split(os.sep)[0]
    return {"shm_types": 0, "rt": 1, "services": 2, "tools": 3, "benches": 4, "tests": 4}.get(top)


members = {p["name"]: p for p in meta["packages"]}
bad = []
for pkg in meta["packages"]:
    own = layer(pkg["manifest_path"])
    if own is None:
        bad.append(f"{pkg['name']}: not in a known layer folder ({pkg['manifest_path']})")
        continue
    for dep in pkg["dependencies"]:
        if dep["name"] not in members or dep.get("path") is None:
            continue
        theirs = layer(members[dep["name"]]["manifest_path"])
        if theirs is not None and theirs > own:
            kind = dep.get("kind") or "normal"
            bad.append(
                f"{pkg['name']} (layer {own}) depends on {dep['name']} (layer {theirs}) [{kind}]"
            )

if bad:
    print("upward dependencies (shm_types, rt <- services <- tools <- benches/tests):")
    for b in bad:
        print("  " + b)
    sys.exit(1)
print(f"dependency direction: ok ({len(members)} crates)")
