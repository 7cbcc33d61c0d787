#!/usr/bin/env python3
"""Checks the crate layering rules of docs/architecture.md.

1. From `cargo metadata`: no workspace crate reaches a crate it must not depend on, through
   normal or build dependencies, directly or transitively (dev-dependencies are not checked:
   a test may use anything).
2. From `cargo tree`: didsee-backends without default features (a fill-only daemon) does not
   reach candle-core.

Prints one line per violation with the path of crates and exits 1; exits 0 when all hold.
`--self-test` checks the checker itself on small made-up graphs.
"""
import argparse
import fnmatch
import json
import subprocess
import sys
from collections import deque

# crate -> the crates (fnmatch patterns) it must not reach.
FORBIDDEN = {
    "didsee-proto": ["didsee-*"],
    "didsee-client": ["didsee-model", "candle-core", "candle-nn", "didsee-backends",
                      "didsee-lab", "didsee-service"],
    "didsee-model": ["didsee-proto", "didsee-client", "iceoryx2", "didsee-backends",
                     "didsee-lab", "didsee-service"],
    "didsee-backends": ["didsee-service", "didsee-lab", "didsee-client"],
    "didsee-lab": ["didsee-service"],
}
FILL_ONLY = ["cargo", "tree", "--locked", "-p", "didsee-backends", "--no-default-features",
             "-e", "normal,build", "--prefix", "depth"]


def layer_violations(metadata):
    """One message per (crate, forbidden crate) pair reachable, with the shortest path."""
    name = {p["id"]: p["name"] for p in metadata["packages"]}
    edges = {
        node["id"]: [d["pkg"] for d in node["deps"]
                     if any(k["kind"] in (None, "build") for k in d["dep_kinds"])]
        for node in metadata["resolve"]["nodes"]
    }
    out = []
    for start in metadata["workspace_members"]:
        patterns = FORBIDDEN.get(name[start], [])
        if not patterns:
            continue
        parent = {start: None}
        queue = deque([start])
        while queue:
            pkg = queue.popleft()
            for dep in edges.get(pkg, []):
                if dep not in parent:
                    parent[dep] = pkg
                    queue.append(dep)
        for pkg in sorted(parent, key=lambda p: name[p]):
            if pkg != start and any(fnmatch.fnmatchcase(name[pkg], p) for p in patterns):
                path = []
                while pkg is not None:
                    path.append(name[pkg])
                    pkg = parent[pkg]
                out.append(f"forbidden dependency: {' -> '.join(reversed(path))} "
                           f"({path[-1]} must not depend on {path[0]})")
    return out


def fill_only_violations(tree):
    """`cargo tree --prefix depth` output of fill-only didsee-backends -> messages."""
    stack = []
    for line in tree.splitlines():
        digits = len(line) - len(line.lstrip("0123456789"))
        if not digits or not line[digits:].strip():
            continue
        depth, crate = int(line[:digits]), line[digits:].split()[0]
        del stack[depth:]
        stack.append(crate)
        if crate == "candle-core":
            return [f"fill-only build reaches candle-core: {' -> '.join(stack)} "
                    "(didsee-backends --no-default-features must build without candle)"]
    return []


def self_test():
    def meta(members, deps):
        """deps: (from, to, kind) with kind None (normal), 'build' or 'dev'."""
        names = sorted({n for e in deps for n in e[:2]} | set(members))
        nodes = {n: [] for n in names}
        for a, b, kind in deps:
            nodes[a].append({"name": b, "pkg": b, "dep_kinds": [{"kind": kind, "target": None}]})
        return {"packages": [{"id": n, "name": n} for n in names],
                "workspace_members": members,
                "resolve": {"nodes": [{"id": n, "deps": d} for n, d in nodes.items()]}}

    members = ["didsee-proto", "didsee-client", "didsee-model", "didsee-backends", "didsee-lab"]
    clean = [("didsee-client", "didsee-proto", None), ("didsee-proto", "iceoryx2", None),
             ("didsee-model", "candle-core", None), ("didsee-backends", "didsee-proto", None),
             ("didsee-backends", "didsee-model", None), ("didsee-lab", "didsee-backends", None),
             ("didsee-lab", "didsee-client", None),
             ("didsee-client", "didsee-model", "dev")]  # dev-dependencies are allowed
    bad = clean + [("didsee-client", "helper", None), ("helper", "didsee-model", "build")]
    failures = []
    if got := layer_violations(meta(members, clean)):
        failures.append(f"clean graph reported: {got}")
    want = "didsee-client -> helper -> didsee-model -> candle-core"
    got = layer_violations(meta(members, bad))
    if not any(want in line for line in got):
        failures.append(f"missed {want!r}, got {got}")
    fill = "0didsee-backends v0.1.0\n1didsee-proto v0.1.0\n2iceoryx2 v0.10.0\n"
    model = fill + "1didsee-model v0.1.0\n2candle-core v0.11.1\n"
    if fill_only_violations(fill):
        failures.append("fill-only tree without candle reported")
    if "didsee-backends -> didsee-model -> candle-core" not in "".join(fill_only_violations(model)):
        failures.append("fill-only tree with candle-core not reported")
    for f in failures:
        print(f"self-test FAILED: {f}")
    print("self-test passed" if not failures else "self-test failed")
    return 1 if failures else 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--metadata", help="read `cargo metadata --format-version 1` JSON from FILE")
    ap.add_argument("--tree", help="read the fill-only `" + " ".join(FILL_ONLY) + "` output from FILE")
    ap.add_argument("--self-test", action="store_true", help="check the checker and exit")
    args = ap.parse_args()
    if args.self_test:
        return self_test()

    def read(path, cmd):
        if path:
            with open(path, encoding="utf-8") as f:
                return f.read()
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode:
            sys.exit(f"`{' '.join(cmd)}` failed:\n{run.stderr.strip()}")
        return run.stdout

    metadata = json.loads(read(args.metadata, ["cargo", "metadata", "--format-version", "1",
                                               "--locked"]))
    members = {p["name"] for p in metadata["packages"] if p["id"] in metadata["workspace_members"]}
    problems = layer_violations(metadata)
    if "didsee-backends" in members or args.tree:
        problems += fill_only_violations(read(args.tree, FILL_ONLY))
    else:
        problems.append("didsee-backends is not a workspace member (the fill-only check needs it)")
    for p in problems:
        print(p)
    print(f"layering: {len(problems)} violation(s) in {len(members)} workspace crates"
          if problems else f"layering: ok ({len(members)} workspace crates)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
