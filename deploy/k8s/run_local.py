#!/usr/bin/env python3
"""Runs the Kubernetes build's Jobs on this machine, in their order, as a dry run before a cluster.

Each Job's one container command runs as a local process: the codebook Job, then every index of the
Indexed build Job (JOB_COMPLETION_INDEX set, one after the other), then the merge Job. Each volume the pod
mounts is a folder here (--volume NAME=DIR, NAME as in the pod's `volumes`); its mountPath is rewritten to
that folder in the command and the env values. The container's env is added to this one's, and `geoloc`
is the binary given with --geoloc (first on PATH). Each pod's output goes to LOGS/<job>-<index>.log (the
`kubectl logs` of a cluster). A pod that exits non-zero stops the run with its exit code, as a failed
index stops the Job before the merge. A manifest it cannot read, or a volume without a folder, exits 2.

Usage: deploy/k8s/run_local.py --geoloc BIN --volume data=DIR --volume config=DIR [--logs DIR]
         [codebook-job.yaml build-job.yaml merge-job.yaml]
"""
import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import yaml


def fail(msg):
    """Bad input: the message on stderr, exit 2."""
    print(f"run_local.py: {msg}", file=sys.stderr)
    sys.exit(2)


def remap(text, mounts):
    """`text` with each mountPath, where it starts a path, replaced by its folder here."""
    for mount, host in mounts:
        text = re.sub(r"(?<![\w./-])" + re.escape(mount) + r"(?=/|$|[\s\"')])", lambda _: host, text)
    return text


def pods(job):
    """(name, JOB_COMPLETION_INDEX or None) of each pod the Job runs to completion."""
    spec = job["spec"]
    name = job["metadata"]["name"]
    n = spec.get("completions", 1)
    if spec.get("completionMode") == "Indexed":
        return [(f"{name}-{i}", i) for i in range(n)]
    return [(name, None)]


def run_job(path, geoloc, volumes, logs):
    try:
        job = yaml.safe_load(Path(path).read_text())
        pod = job["spec"]["template"]["spec"]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
        fail(f"{path}: not a readable Job manifest ({type(e).__name__}: {e})")
    containers = pod.get("containers", [])
    if len(containers) != 1:
        fail(f"{path}: one container expected")
    c = containers[0]
    missing = [v["name"] for v in pod.get("volumes", []) if v["name"] not in volumes]
    if missing:
        fail(f"{path}: give a folder for volume(s) {missing} with --volume NAME=DIR")
    mounts = sorted(((m["mountPath"].rstrip("/"), volumes[m["name"]]) for m in c.get("volumeMounts", [])),
                    key=lambda m: -len(m[0]))
    cmd = [remap(a, mounts) for a in c.get("command", []) + c.get("args", [])]
    env = dict(os.environ)
    env["PATH"] = f"{Path(geoloc).parent}{os.pathsep}{env.get('PATH', '')}"
    for e in c.get("env", []):
        env[e["name"]] = remap(str(e.get("value", "")), mounts)
    for name, index in pods(job):
        if index is not None:
            env["JOB_COMPLETION_INDEX"] = str(index)
        log = Path(logs) / f"{name}.log"
        with open(log, "wb") as f:
            rc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
        print(f"run_local.py: {name}: exit {rc} (log {log})")
        if rc != 0:
            return rc
    return 0


def main():
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--geoloc", required=True, help="the geoloc binary the containers run")
    ap.add_argument("--volume", action="append", default=[], metavar="NAME=DIR",
                    help="a folder here for the pod volume NAME (repeat for each volume)")
    ap.add_argument("--logs", default=".", help="folder for the pods' logs (default: here)")
    ap.add_argument("manifests", nargs="*",
                    default=[str(here / n) for n in ("codebook-job.yaml", "build-job.yaml", "merge-job.yaml")])
    a = ap.parse_args()
    volumes = {}
    for v in a.volume:
        name, sep, d = v.partition("=")
        if not sep or not name or not Path(d).is_dir():
            ap.error(f"--volume {v}: expected NAME=DIR with an existing folder")
        volumes[name] = str(Path(d).resolve())
    geoloc = Path(a.geoloc)
    if not (geoloc.is_file() and os.access(geoloc, os.X_OK)):
        ap.error(f"--geoloc {a.geoloc}: not an executable file")
    if geoloc.name != "geoloc":
        ap.error("--geoloc must name a file called geoloc (the containers run `geoloc`)")
    Path(a.logs).mkdir(parents=True, exist_ok=True)
    for m in a.manifests:
        rc = run_job(m, str(geoloc.resolve()), volumes, a.logs)
        if rc != 0:
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
