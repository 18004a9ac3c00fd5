#!/usr/bin/env python3
"""Checks the Kubernetes manifests of the sharded database build without a cluster.

Every field name is checked against the Kubernetes API models of the official Python client (pinned by
scripts/setup.sh; it knows batch/v1 up to backoffLimitPerIndex), so a typo or a misplaced field fails;
then the rules the build depends on: a codebook Job (`build-db --codebook-only`) on the build's config
and volume whose output every shard reads with --codebook, exit 2 failing it; an Indexed Job whose
completions, parallelism and GEOLOC_SHARD_COUNT agree, `--shard auto` with `{index}` in --out, a retry
limit per index, exit 2 failing the index, resource requests, restartPolicy Never; and a merge Job on the
same volume with the same count.

Usage: .venv/bin/python deploy/k8s/validate.py [codebook-job.yaml build-job.yaml merge-job.yaml]
(exit 1 on any problem)
"""
import re
import sys
from pathlib import Path

import yaml
from kubernetes import client

PRIMITIVE = {"str", "int", "bool", "float", "object", "date", "datetime"}


def check_fields(value, type_name, path, problems):
    """Walks `value` against the client's model `type_name` (e.g. 'V1Job', 'list[V1Container]')."""
    if value is None:
        return
    m = re.fullmatch(r"list\[(.+)\]", type_name)
    if m:
        if not isinstance(value, list):
            problems.append(f"{path}: expected a list")
            return
        for i, v in enumerate(value):
            check_fields(v, m.group(1), f"{path}[{i}]", problems)
        return
    m = re.fullmatch(r"dict\((\w+), (.+)\)", type_name)
    if m:
        if not isinstance(value, dict):
            problems.append(f"{path}: expected a map")
            return
        for k, v in value.items():
            check_fields(v, m.group(2), f"{path}.{k}", problems)
        return
    if type_name in PRIMITIVE:
        return
    model = getattr(client, type_name, None)
    if model is None:
        problems.append(f"{path}: unknown model {type_name}")
        return
    if not isinstance(value, dict):
        problems.append(f"{path}: expected an object ({type_name})")
        return
    by_json = {j: py for py, j in model.attribute_map.items()}
    for k, v in value.items():
        if k not in by_json:
            problems.append(f"{path}.{k}: no such field in {type_name}")
            continue
        check_fields(v, model.openapi_types[by_json[k]], f"{path}.{k}", problems)


def env_of(container):
    return {e["name"]: e.get("value") for e in container.get("env", [])}


def volume_claims(spec):
    return {v["name"]: v.get("persistentVolumeClaim", {}).get("claimName") for v in spec.get("volumes", [])}


def command_of(container):
    return container.get("command", []) + container.get("args", [])


def arg_of(cmd, flag):
    """The value after `flag` in a command line, or None."""
    return cmd[cmd.index(flag) + 1] if flag in cmd and cmd.index(flag) + 1 < len(cmd) else None


def config_maps(spec):
    return {v.get("configMap", {}).get("name") for v in spec.get("volumes", [])} - {None}


def fails_on_exit_2(spec, actions):
    rules = spec.get("podFailurePolicy", {}).get("rules", [])
    return any(r.get("action") in actions and 2 in r.get("onExitCodes", {}).get("values", [])
               and r["onExitCodes"].get("operator") == "In" for r in rules)


def check_job(where, spec, fail_actions, what, problems):
    """What every build Job needs: restartPolicy Never, exit 2 failing `what` (through one of
    `fail_actions`), one container, and resource requests; returns that container or None."""
    pod = spec["template"]["spec"]
    if pod.get("restartPolicy") != "Never":
        problems.append(f"{where}: restartPolicy must be Never (podFailurePolicy needs it)")
    if not fails_on_exit_2(spec, fail_actions):
        problems.append(f"{where}: exit code 2 (bad input) must fail the {what}, not be retried")
    cs = pod.get("containers", [])
    if len(cs) != 1:
        problems.append(f"{where}: one container expected")
        return None
    req = cs[0].get("resources", {}).get("requests", {})
    if "cpu" not in req or "memory" not in req:
        problems.append(f"{where}: resources.requests needs cpu and memory (build-db --plan gives them)")
    return cs[0]


def check_codebook(cb_path, cb, build_pod, build_cmd, problems):
    """The codebook Job against the build Job that reads its output."""
    where = Path(cb_path).name
    pod = cb["spec"]["template"]["spec"]
    c = check_job(where, cb["spec"], ("FailJob",), "Job", problems)
    if c is None:
        return
    cmd = command_of(c)
    if cmd[:2] != ["geoloc", "build-db"] or "--codebook-only" not in cmd:
        problems.append(f"{where}: the container must run `geoloc build-db --codebook-only`")
    out = arg_of(cmd, "--out")
    if arg_of(build_cmd, "--codebook") != out:
        problems.append(f"{where}: the build's --codebook ({arg_of(build_cmd, '--codebook')}) must be "
                        f"this Job's --out ({out})")
    if arg_of(cmd, "--config") != arg_of(build_cmd, "--config"):
        problems.append(f"{where}: --config must be the build's ({arg_of(build_cmd, '--config')}): a "
                        "codebook of another config is refused by the shards")
    claims = set(volume_claims(pod).values()) - {None}
    build_claims = set(volume_claims(build_pod).values()) - {None}
    if claims != build_claims or config_maps(pod) != config_maps(build_pod):
        problems.append(f"{where}: must mount the build's volume and config map "
                        f"({sorted(build_claims)}, {sorted(config_maps(build_pod))})")


def check(codebook_path, build_path, merge_path):
    problems = []
    docs = {}
    for p in (codebook_path, build_path, merge_path):
        try:
            d = yaml.safe_load(Path(p).read_text())
        except (OSError, yaml.YAMLError) as e:
            return [f"{p}: {e}"]
        if not isinstance(d, dict) or d.get("apiVersion") != "batch/v1" or d.get("kind") != "Job":
            problems.append(f"{p}: not a batch/v1 Job")
            continue
        check_fields(d, "V1Job", Path(p).name, problems)
        docs[p] = d
    if problems:
        return problems
    b, m = docs[build_path]["spec"], docs[merge_path]["spec"]
    where = Path(build_path).name
    if b.get("completionMode") != "Indexed":
        problems.append(f"{where}: completionMode must be Indexed (the index is the shard)")
    n = b.get("completions")
    if not isinstance(n, int) or n < 1:
        problems.append(f"{where}: completions must be the shard count")
    if not isinstance(b.get("parallelism"), int) or not 1 <= b["parallelism"] <= (n or 0):
        problems.append(f"{where}: parallelism must be 1..completions")
    if not isinstance(b.get("backoffLimitPerIndex"), int):
        problems.append(f"{where}: backoffLimitPerIndex must limit retries per shard")
    pod = b["template"]["spec"]
    c = check_job(where, b, ("FailIndex", "FailJob"), "index", problems)
    if c is None:
        return problems
    cmd = command_of(c)
    if cmd[:2] != ["geoloc", "build-db"]:
        problems.append(f"{where}: the container must run `geoloc build-db`")
    def arg(flag):
        return arg_of(cmd, flag)
    if arg("--shard") != "auto":
        problems.append(f"{where}: --shard auto (the index from JOB_COMPLETION_INDEX)")
    if "{index}" not in (arg("--out") or ""):
        problems.append(f"{where}: --out must contain {{index}} (one path per shard)")
    if "--resume" not in cmd:
        problems.append(f"{where}: --resume, so that a retried pod continues from its checkpoints")
    if env_of(c).get("GEOLOC_SHARD_COUNT") != str(n):
        problems.append(f"{where}: GEOLOC_SHARD_COUNT must equal completions ({n})")
    mc = m["template"]["spec"]["containers"][0]
    mwhere = Path(merge_path).name
    if env_of(mc).get("GEOLOC_SHARD_COUNT") != str(n):
        problems.append(f"{mwhere}: GEOLOC_SHARD_COUNT must equal the build's completions ({n})")
    if "merge-db" not in " ".join(command_of(mc)):
        problems.append(f"{mwhere}: the merge Job must run geoloc merge-db")
    claims_b, claims_m = set(volume_claims(pod).values()) - {None}, set(volume_claims(m["template"]["spec"]).values()) - {None}
    if not claims_b or claims_b != claims_m:
        problems.append(f"{mwhere}: must mount the build's volume ({sorted(claims_b)}), has {sorted(claims_m)}")
    out_dir = str(Path(arg("--out") or "").parent)
    if out_dir not in " ".join(mc.get("command", [])):
        problems.append(f"{mwhere}: must read the shards from {out_dir}")
    check_codebook(codebook_path, docs[codebook_path], pod, cmd, problems)
    return problems


def main():
    here = Path(__file__).resolve().parent
    args = sys.argv[1:] or [str(here / n) for n in ("codebook-job.yaml", "build-job.yaml", "merge-job.yaml")]
    if len(args) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    problems = check(*args)
    for p in problems:
        print(f"validate.py: {p}", file=sys.stderr)
    if not problems:
        print(f"validate.py: {', '.join(args)} are valid")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
