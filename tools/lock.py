"""Write requirements.lock: every distribution singer installs, pinned to one file by its sha256.

Usage (from the repository root; `make lock` runs the first form with the Makefile's PY):

    python3.11 tools/lock.py              # keep the locked versions that still fit pyproject.toml
    python3.11 tools/lock.py --upgrade    # resolve everything anew, to the newest versions that fit
    python3.11 tools/lock.py --output FILE

A throwaway venv with the newest pip resolves `-e .[test]`, the build backend (pyproject's
[build-system] requires, since `make install` builds singer without an isolated build env) and
pip itself with `pip install --dry-run --ignore-installed --report`, under the pip configuration
in force, so torch resolves to the CPU wheel in the find-links folder. Without --upgrade the
current lock's versions go in as constraints, so adding one dependency does not move the others;
when they cannot all hold (say pyproject now pins another torch) it frees the versions of the
packages pyproject names itself, and failing that resolves anew.
The versions that changed are printed either way.

The lock is valid for the interpreter and platform that made it (the header says which): wheels
with compiled code differ per CPython version and platform, so run it with the Python that
`make install` uses. Stdlib only: it must run before any venv exists.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINE = re.compile(r"^([A-Za-z0-9._-]+)==(\S+)")


def canonical(name: str) -> str:
    """PEP 503 name, so `PyYAML` and `pyyaml` are one entry."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_pins(lock: Path) -> dict[str, str]:
    """{name: version} of an existing lock (empty when there is none)."""
    if not lock.exists():
        return {}
    pins = {}
    for line in lock.read_text().splitlines():
        m = LINE.match(line.strip())
        if m:
            pins[canonical(m.group(1))] = m.group(2)
    return pins


def sha256_of(item: dict) -> str:
    info = item["download_info"]
    archive = info.get("archive_info")
    if archive is None:
        raise SystemExit(f"{item['metadata']['name']}: resolved to {info['url']}, not an archive; "
                         "a lock can only pin files")
    hashes = archive.get("hashes") or dict([archive["hash"].split("=", 1)] if "hash" in archive else [])
    if "sha256" not in hashes:
        raise SystemExit(f"{item['metadata']['name']}: no sha256 for {info['url']}")
    return hashes["sha256"]


def resolve(python: Path, roots: list[str], constraints: Path | None, report: Path) -> subprocess.CompletedProcess:
    cmd = [str(python), "-m", "pip", "install", "--quiet", "--dry-run", "--ignore-installed",
           "--report", str(report), *roots]
    if constraints is not None:
        cmd += ["-c", str(constraints)]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--output", type=Path, default=ROOT / "requirements.lock")
    ap.add_argument("--upgrade", action="store_true", help="ignore the current lock's versions")
    args = ap.parse_args(argv)

    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    extras = ",".join(sorted(pyproject["project"].get("optional-dependencies", {})))
    roots = ["-e", f".[{extras}]" if extras else ".", *pyproject["build-system"]["requires"], "pip"]
    old = read_pins(args.output)

    with tempfile.TemporaryDirectory(prefix="singer-lock-") as tmp:
        tmp = Path(tmp)
        subprocess.run([sys.executable, "-m", "venv", str(tmp / "venv")], check=True)
        python = tmp / "venv" / "bin" / "python"
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--upgrade", "pip"], check=True)
        report = tmp / "report.json"
        # Tries, most kept first: every locked version; all but those of the packages pyproject
        # names itself (one of them may have had its specifier changed); none.
        direct = {canonical(re.match(r"[A-Za-z0-9._-]+", r).group()) for r in roots[2:]
                  + pyproject["project"]["dependencies"]
                  + [r for rs in pyproject["project"].get("optional-dependencies", {}).values() for r in rs]}
        tries = [] if args.upgrade or not old else [old, {n: v for n, v in old.items() if n not in direct}]
        for keep in [*tries, {}]:
            pins = None
            if keep:
                pins = tmp / "pins.txt"
                pins.write_text("".join(f"{n}=={v}\n" for n, v in sorted(keep.items())))
            proc = resolve(python, roots, pins, report)
            if proc.returncode == 0:
                break
            if keep:
                why = (proc.stderr.strip().splitlines() or ["?"])[-1]
                print(f"{len(keep)} locked versions do not resolve together ({why}); keeping fewer", file=sys.stderr)
        if proc.returncode != 0:
            sys.stderr.write(proc.stdout + proc.stderr)
            return proc.returncode
        data = json.loads(report.read_text())

    own = canonical(pyproject["project"]["name"])
    entries = {}
    for item in data["install"]:
        name = canonical(item["metadata"]["name"])
        if name == own:
            continue  # installed editable from the checkout, not from the lock
        entries[name] = (item["metadata"]["version"], sha256_of(item))

    env = data["environment"]
    header = [
        "# requirements.lock: exact versions and sha256 of every distribution singer installs",
        "# (runtime, the test extra, the build backend and pip). Made by `make lock` (tools/lock.py)",
        "# from pyproject.toml; do not edit by hand. `make install` installs it with --require-hashes.",
        f"# For {env['implementation_name']} {env['python_version']} on {env['sys_platform']} "
        f"{env['platform_machine']}; resolved by pip {data['pip_version']} "
        f"(Python {env['python_full_version']}).",
    ]
    body = [f"{n}=={v} --hash=sha256:{h}" for n, (v, h) in sorted(entries.items())]
    tmp_out = args.output.with_name(args.output.name + ".tmp")
    tmp_out.write_text("\n".join(header + body) + "\n")
    tmp_out.replace(args.output)

    new = {n: v for n, (v, _) in entries.items()}
    for n in sorted(old.keys() | new.keys()):
        if old.get(n) != new.get(n):
            print(f"  {n}: {old.get(n, '-')} -> {new.get(n, '-')}")
    print(f"wrote {args.output.relative_to(ROOT) if args.output.is_relative_to(ROOT) else args.output}: "
          f"{len(entries)} distributions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
