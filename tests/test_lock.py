"""requirements.lock agrees with pyproject.toml, is closed under the locked packages' own
requirements, and is what this environment has installed; and the checks catch a tampered lock."""

from __future__ import annotations

import importlib.metadata
import platform
import re
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
LOCK = REPO / "requirements.lock"
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
ENTRY = re.compile(r"^(?P<name>[A-Za-z0-9._-]+)==(?P<version>\S+)(?P<hashes>( --hash=sha256:[0-9a-f]{64})+)$")
HEADER_ENV = re.compile(r"^# For (\S+) (\S+) on (\S+) (\S+);", re.M)


def parse_lock(text: str) -> tuple[dict[str, str], list[str]]:
    """({name: version}, problems) of a lock's text."""
    pins, problems = {}, []
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        m = ENTRY.match(line)
        if m is None:
            problems.append(f"not `name==version --hash=sha256:...`: {line!r}")
            continue
        name = canonicalize_name(m["name"])
        if name in pins:
            problems.append(f"{name} locked twice")
        pins[name] = m["version"]
    return pins, problems


def roots(pyproject: dict) -> list[tuple[Requirement, str]]:
    """What `make install` asks for, each with where it is declared: singer's dependencies and
    every extra, the build backend (singer is built without isolation) and pip."""
    project = pyproject["project"]
    out = [(Requirement(r), "dependencies") for r in project["dependencies"]]
    for extra, reqs in project.get("optional-dependencies", {}).items():
        out += [(Requirement(r), f"extra {extra}") for r in reqs]
    out += [(Requirement(r), "build-system") for r in pyproject["build-system"]["requires"]]
    return out + [(Requirement("pip"), "the installer")]


def applies(req: Requirement, extras: set[str]) -> bool:
    """Whether `req` is required here, for a distribution asked for with these extras."""
    return req.marker is None or any(req.marker.evaluate({"extra": e}) for e in {""} | extras)


def satisfied(req: Requirement, pins: dict[str, str], why: str) -> list[str]:
    name = canonicalize_name(req.name)
    if name not in pins:
        return [f"{req} ({why}) is not in the lock"]
    if not req.specifier.contains(Version(pins[name]), prereleases=True):
        return [f"{req} ({why}) but the lock has {name}=={pins[name]}"]
    return []


def pyproject_problems(pins: dict[str, str], pyproject: dict) -> list[str]:
    problems = [p for req, why in roots(pyproject) if applies(req, set()) for p in satisfied(req, pins, why)]
    torch = next(Requirement(r) for r in pyproject["project"]["dependencies"] if r.startswith("torch"))
    pinned = [s.version for s in torch.specifier if s.operator == "=="]
    if len(pinned) != 1:
        problems.append(f"pyproject should pin torch to one version, has {torch}")
    elif "torch" in pins:
        locked = Version(pins["torch"])
        if locked.public != pinned[0] or locked.local != "cpu":
            problems.append(f"torch should be locked to the CPU build of {pinned[0]}, is {pins['torch']}")
    return problems


def closure_problems(pins: dict[str, str], pyproject: dict, requires_of) -> list[str]:
    """Walks the requirements from the roots through each locked distribution's Requires-Dist
    (markers evaluated here, for the extras actually asked of it): each must be locked at a version
    that satisfies it, and every locked entry must be reached (nothing stale)."""
    problems, seen = [], {}  # seen: {name: the extras whose requirements were walked}
    todo = [(req, why) for req, why in roots(pyproject) if applies(req, set())]
    while todo:
        req, why = todo.pop()
        problems += satisfied(req, pins, why)
        name = canonicalize_name(req.name)
        if name not in pins:
            continue
        first = name not in seen
        new = {canonicalize_name(e) for e in req.extras} - seen.get(name, set())
        if not first and not new:
            continue
        seen[name] = seen.get(name, set()) | new
        asked = ([""] if first else []) + sorted(new)  # its base requirements once, then each new extra's
        by = name + (f"[{','.join(sorted(seen[name]))}]" if seen[name] else "")
        for dep in map(Requirement, requires_of(name)):
            if first if dep.marker is None else any(dep.marker.evaluate({"extra": e}) for e in asked):
                todo.append((dep, f"required by {by}"))
    problems += [f"{name}=={pins[name]} is locked but nothing requires it" for name in sorted(pins.keys() - seen.keys())]
    return list(dict.fromkeys(problems))


def installed_requires(name: str) -> list[str]:
    return importlib.metadata.distribution(name).requires or []


def installed_problems(pins: dict[str, str]) -> list[str]:
    problems = []
    for name, version in sorted(pins.items()):
        try:
            have = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            problems.append(f"{name}=={version} is locked but not installed")
            continue
        if Version(have) != Version(version):
            problems.append(f"{name}=={version} is locked but {have} is installed")
    return problems


def lock_is_for_here(text: str) -> bool:
    m = HEADER_ENV.search(text)
    here = (sys.implementation.name, f"{sys.version_info[0]}.{sys.version_info[1]}", sys.platform, platform.machine())
    return m is not None and m.groups() == here


@pytest.fixture(scope="module")
def lock_text() -> str:
    return LOCK.read_text()


def test_lock_is_well_formed(lock_text):
    pins, problems = parse_lock(lock_text)
    assert not problems, problems
    assert len(pins) > 10
    names = [canonicalize_name(m["name"]) for m in map(ENTRY.match, lock_text.splitlines()) if m]
    assert names == sorted(names), "the lock's lines are sorted by name, so a diff shows what moved"
    assert HEADER_ENV.search(lock_text), "the header names the interpreter and platform the lock is for"


def test_lock_satisfies_pyproject(lock_text):
    pins, _ = parse_lock(lock_text)
    assert not pyproject_problems(pins, PYPROJECT), pyproject_problems(pins, PYPROJECT)


def _here(lock_text):
    if not lock_is_for_here(lock_text):
        pytest.skip("the lock is for another interpreter or platform; markers would evaluate differently")


def test_lock_is_closed_under_requires_dist(lock_text):
    _here(lock_text)
    pins, _ = parse_lock(lock_text)
    problems = closure_problems(pins, PYPROJECT, installed_requires)
    assert not problems, problems


def test_installed_environment_is_the_lock(lock_text):
    _here(lock_text)
    pins, _ = parse_lock(lock_text)
    problems = installed_problems(pins)
    assert not problems, f"run `make install`: {problems}"


def _tamper(text: str, name: str, line: str | None) -> str:
    """The lock with `name`'s line replaced by `line` (or dropped)."""
    out = []
    for ln in text.splitlines():
        m = ENTRY.match(ln)
        if m and canonicalize_name(m["name"]) == name:
            if line is not None:
                out.append(line)
        else:
            out.append(ln)
    return "\n".join(out) + "\n"


HASH = " --hash=sha256:" + "0" * 64
# pyproject's shape, fixed, so these checks of the checks hold whatever pyproject pins next.
SAMPLE_PYPROJECT = {"project": {"dependencies": ["torch==2.13.0", "numpy", "gymnasium>=1.1"],
                                "optional-dependencies": {"test": ["pytest-xdist"]}},
                    "build-system": {"requires": ["setuptools>=68"]}}


@pytest.mark.parametrize("name, line, expect", [
    ("numpy", None, "numpy (dependencies) is not in the lock"),
    ("pytest-xdist", None, "pytest-xdist (extra test) is not in the lock"),
    ("setuptools", None, "(build-system) is not in the lock"),
    ("torch", "torch==2.14.1" + HASH, "torch==2.13.0 (dependencies) but the lock has torch==2.14.1"),
    ("torch", "torch==2.13.0" + HASH, "torch should be locked to the CPU build of 2.13.0"),
    ("gymnasium", "gymnasium==1.0.0" + HASH, "gymnasium>=1.1 (dependencies) but the lock has gymnasium==1.0.0"),
])
def test_pyproject_check_catches_a_tampered_lock(lock_text, name, line, expect):
    pins, _ = parse_lock(_tamper(lock_text, name, line))
    problems = pyproject_problems(pins, SAMPLE_PYPROJECT)
    assert any(expect in p for p in problems), problems


@pytest.mark.parametrize("line, expect", [
    ("numpy==2.4.6", "not `name==version --hash=sha256:...`"),
    ("numpy==2.4.6 --hash=sha256:abc", "not `name==version --hash=sha256:...`"),
])
def test_format_check_catches_a_line_without_a_full_hash(lock_text, line, expect):
    _, problems = parse_lock(_tamper(lock_text, "numpy", line))
    assert any(expect in p for p in problems), problems


def test_format_check_catches_a_duplicate(lock_text):
    _, problems = parse_lock(lock_text + "NumPy==2.4.6" + HASH + "\n")
    assert "numpy locked twice" in problems


def test_closure_check_catches_a_missing_and_a_stale_entry():
    pyproject = {"project": {"dependencies": ["a", "b[x]"], "optional-dependencies": {}},
                 "build-system": {"requires": []}}
    requires = {
        "a": ["c>=2", "d; extra == 'x'", "e; sys_platform == 'nonesuch'"],
        "b": ["f; extra == 'x'", "g; extra == 'y'", "b[z]; extra == 'x'", "h; extra == 'z'"],
        "c": [], "f": [], "h": [], "pip": [], "stale": [],
    }
    pins = {n: "1.0" for n in ("a", "b", "c", "f", "h", "pip", "stale")}
    problems = closure_problems(pins, pyproject, requires.__getitem__)
    assert sorted(problems) == sorted([
        "c>=2 (required by a) but the lock has c==1.0",
        "stale==1.0 is locked but nothing requires it",
    ]), problems
    pins["c"] = "2.0"
    del pins["stale"]
    assert closure_problems(pins, pyproject, requires.__getitem__) == []
    del pins["h"]  # needed through b[x] -> b[z] -> h
    assert closure_problems(pins, pyproject, requires.__getitem__) == ["h; extra == \"z\" (required by b[x,z]) is not in the lock"]


def test_closure_check_catches_a_dropped_transitive_dependency(lock_text):
    _here(lock_text)
    if "numba" not in parse_lock(lock_text)[0]:
        pytest.skip("numba is no longer locked")
    pins, _ = parse_lock(_tamper(lock_text, "llvmlite", None))
    problems = closure_problems(pins, PYPROJECT, installed_requires)
    assert any(p.startswith("llvmlite") and "(required by numba) is not in the lock" in p for p in problems), problems
