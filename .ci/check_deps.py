#!/usr/bin/env python3
"""Fails when a workspace crate depends on a crate of a higher layer.

Layers, bottom up (ARCHITECTURE.md draws them):
  0  the contracts: rt/clock (the time base), shm_types (the bus), rt/robots (the robot profile)
  1  rt: the real-time kit
  2  services/hardware/*: the libraries that talk to the robot's hardware (drivers, board logic)
  3  services/<process>: the processes on the robot
  4  tools/*: the launcher, the gap tool and the simulators that stand in for the robot
  5  benches, tests
A crate may depend on crates of its own layer or below, never above, so the folders say what
a crate is.

A process does not depend on another process, but through a pair listed in SERVICE_EXCEPTIONS
with its reason.

Code outside a process's crate (the tools, benches, tests, other processes) reaches it only
through its face, the names its lib.rs exports at the root (`control::ControlConfig`,
`inference::main_from_args`): never through one of its file modules (`control::config::...`),
which stay free to move. Libraries (layers 0 to 2) are exempt: their modules are their
interface.
"""
import re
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


PROCESSES = 3


def layer(manifest_path):
    rel = os.path.relpath(os.path.dirname(manifest_path), root)
    parts = rel.split(os.sep)
    if parts[:2] in (["rt", "clock"], ["rt", "robots"]):
        return 0
    if parts[:2] == ["services", "hardware"]:
        return 2
    return {"shm_types": 0, "rt": 1, "services": PROCESSES, "tools": 4, "benches": 5, "tests": 5}.get(
        parts[0]
    )


# (process, process it depends on, dependency kind) -> why.
SERVICE_EXCEPTIONS = {
    ("bridge", "logger", "normal"): "the bridge publishes the logger's JSON encoding and schemas "
    "through its recorder, so a live view and a recording look the same",
}

members = {p["name"]: p for p in meta["packages"]}
bad = []
services_bad = []
for pkg in meta["packages"]:
    own = layer(pkg["manifest_path"])
    if own is None:
        bad.append(f"{pkg['name']}: not in a known layer folder ({pkg['manifest_path']})")
        continue
    for dep in pkg["dependencies"]:
        if dep["name"] not in members or dep.get("path") is None:
            continue
        theirs = layer(members[dep["name"]]["manifest_path"])
        kind = dep.get("kind") or "normal"
        if theirs is not None and theirs > own:
            bad.append(
                f"{pkg['name']} (layer {own}) depends on {dep['name']} (layer {theirs}) [{kind}]"
            )
        if (
            own == PROCESSES
            and theirs == PROCESSES
            and dep["name"] != pkg["name"]
            and (pkg["name"], dep["name"], kind) not in SERVICE_EXCEPTIONS
        ):
            services_bad.append(f"{pkg['name']} depends on the process {dep['name']} [{kind}]")

if bad:
    print(
        "upward dependencies (contracts <- rt <- services/hardware <- services <- tools "
        "<- benches/tests):"
    )
    for b in bad:
        print("  " + b)
if services_bad:
    print("process-to-process dependencies outside the listed exceptions:")
    for b in services_bad:
        print("  " + b)

def file_modules(lib_rs):
    """The `pub mod x;` of a lib.rs: modules in their own files (inline `pub mod x {` is face)."""
    with open(lib_rs, encoding="utf-8") as f:
        return set(re.findall(r"^\s*pub\s+mod\s+([a-z_][a-z0-9_]*)\s*;", f.read(), re.M))


def rust_files(top):
    for dirpath, dirnames, filenames in os.walk(top):
        dirnames[:] = [d for d in dirnames if d not in ("target", ".git", ".venv")]
        for fn in filenames:
            if fn.endswith(".rs"):
                yield os.path.join(dirpath, fn)


face_bad = []
for pkg in meta["packages"]:
    crate_dir = os.path.dirname(pkg["manifest_path"])
    if layer(pkg["manifest_path"]) != PROCESSES:
        continue
    lib = [t for t in pkg["targets"] if "lib" in t["kind"]]
    if not lib:
        continue
    name = lib[0]["name"].replace("-", "_")
    mods = file_modules(lib[0]["src_path"])
    deep = re.compile(r"\b" + name + r"::(?:\{[^}]*?\b)?(" + "|".join(sorted(mods)) + r")::")
    if not mods:
        continue
    for path in rust_files(root):
        if os.path.commonpath([path, crate_dir]) == crate_dir:
            continue
        with open(path, encoding="utf-8") as f:
            text = f.read()
        code = "\n".join(line.split("//", 1)[0] for line in text.split("\n"))
        hits = [(m.start(), m.group(1)) for m in deep.finditer(code)]
        # `use name::{a, b::c}` over several lines: any `module::` inside the braces.
        for u in re.finditer(r"\buse\s+" + name + r"::\{(.*?)\};", code, re.S):
            for m in re.finditer(r"(?<![\w:])(" + "|".join(sorted(mods)) + r")::", u.group(1)):
                hits.append((u.start(1) + m.start(), m.group(1)))
        for at, module in sorted(set(hits)):
            n = code.count("\n", 0, at) + 1
            face_bad.append(
                f"{os.path.relpath(path, root)}:{n}: `{name}::{module}::…` "
                f"(export what it needs at {name}'s root)"
            )

if face_bad:
    print("code reaching into a service's file modules instead of its root:")
    for b in face_bad:
        print("  " + b)
if bad or services_bad or face_bad:
    sys.exit(1)
print(
    f"dependency direction: ok ({len(members)} crates); processes depend on each other only "
    f"through {len(SERVICE_EXCEPTIONS)} listed exception(s); other code reaches a process only "
    "through its root"
)
