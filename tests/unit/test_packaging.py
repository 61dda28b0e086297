"""Structural facts of the deployment files that could regress unnoticed.

The files' own tools (hadolint, systemd-analyze verify/security, pip --require-hashes) run in
.ci/run; these tests pin what those tools do not know we rely on: a digest-pinned base image,
a health check through `teleop status`, the volumes, a non-root user, a unit that comes back
halted after a fault, and lock files that cover every dependency of pyproject.toml.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from teleop.settings import load_settings

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"
UNIT = ROOT / "packaging" / "teleop.service"
CONTAINER_SETTINGS = ROOT / "packaging" / "container-settings.toml"
RUNTIME_LOCK = ROOT / "requirements.lock"
TEST_LOCK = ROOT / "requirements-test.lock"
RELOCK = "run packaging/update-locks.sh"


# -- Dockerfile -------------------------------------------------------------------------------


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order, comments dropped, continuation lines joined."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in DOCKERFILE.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        keyword, _, args = full.partition(" ")
        out.append((keyword.upper(), args.strip()))
    assert not pending, "Dockerfile ends inside a continued line"
    return out


def final_stage() -> list[tuple[str, str]]:
    instructions = dockerfile_instructions()
    last_from = max(i for i, (kw, _) in enumerate(instructions) if kw == "FROM")
    return instructions[last_from:]


def test_every_external_base_image_is_pinned_by_digest() -> None:
    stages: set[str] = set()
    external = []
    for keyword, args in dockerfile_instructions():
        if keyword != "FROM":
            continue
        words = args.split()
        image = next(w for w in words if not w.startswith("--"))
        earlier_stage = image.lower() in stages or image == "scratch"
        if len(words) >= 3 and words[-2].upper() == "AS":
            stages.add(words[-1].lower())
        if not earlier_stage:
            external.append(image)
    assert external, "no FROM with an image"
    for image in external:
        assert "$" not in image, f"{image}: the base image must be literal to be pinned"
        assert re.fullmatch(r"[\w./-]+:[\w.-]+@sha256:[0-9a-f]{64}", image), (
            f"{image}: pin the base image as name:tag@sha256:<digest>"
        )
        assert image.startswith("python:3.11-slim-bookworm@"), image


def test_healthcheck_asks_the_daemon_through_teleop_status() -> None:
    checks = [args for kw, args in final_stage() if kw == "HEALTHCHECK"]
    assert len(checks) == 1, "one HEALTHCHECK in the final stage"
    assert re.search(r'CMD \["teleop", "status"', checks[0]), checks[0]


def test_volumes_for_sessions_and_calibration() -> None:
    declared: set[str] = set()
    for keyword, args in final_stage():
        if keyword == "VOLUME":
            declared.update(re.findall(r"/[\w./-]+", args))
    settings = load_settings(CONTAINER_SETTINGS)
    assert settings.recording.directory in declared
    assert settings.mapping.calibration_dir in declared


def test_runs_as_a_non_root_user() -> None:
    users = [args for kw, args in final_stage() if kw == "USER"]
    assert users, "the final stage sets no USER: it would run as root"
    user, _, group = users[-1].partition(":")
    assert user not in {"root", "0"} and group not in {"root", "0"}, users[-1]
    assert user.isdigit(), "a numeric USER (hadolint DL3066; Kubernetes runAsNonRoot)"


def test_image_installs_from_the_lock_and_starts_halted() -> None:
    runs = " ".join(args for kw, args in dockerfile_instructions() if kw == "RUN")
    assert re.search(r"pip install --require-hashes\b.* -r requirements\.lock", runs), runs
    assert "--no-deps" in runs
    cmd = [args for kw, args in final_stage() if kw == "CMD"][-1]
    assert '"run"' in cmd and '"--start-halted"' in cmd, cmd


def test_container_settings_put_the_socket_in_the_runtime_directory() -> None:
    settings = load_settings(CONTAINER_SETTINGS)
    assert Path(settings.control.socket).parent == Path("/run/teleop")
    copies = [args for kw, args in final_stage() if kw == "COPY"]
    assert any(
        a.split()[-2:] == ["packaging/container-settings.toml", "/etc/teleop/settings.toml"]
        for a in copies
    ), copies


def test_one_realtime_instruction_for_docker() -> None:
    texts = {
        name: (ROOT / name).read_text(encoding="utf-8")
        for name in ("README.md", "settings.toml", "Dockerfile", "docs/deployment.md")
    }
    for name, text in texts.items():
        assert not re.search(r"docker run[^`\n]*--cap-add[= ]SYS_NICE", text), (
            f"{name} tells docker users --cap-add SYS_NICE; the image runs as non-root, where "
            "only --ulimit rtprio=20 works"
        )
        assert "--ulimit rtprio=20" in text, f"{name} does not say --ulimit rtprio=20"


# -- systemd unit -----------------------------------------------------------------------------


def unit_settings() -> dict[str, dict[str, list[str]]]:
    """section -> key -> values in order (a key may repeat, e.g. SystemCallFilter)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in UNIT.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{line!r} before any [section]"
        assert not line.endswith("\\"), "keep unit lines unbroken"
        key, sep, value = line.partition("=")
        assert sep, f"not a key=value line: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(section: dict[str, list[str]], key: str) -> str:
    values = section.get(key)
    assert values, f"{key}= missing"
    return values[-1]


def test_unit_directories_and_network() -> None:
    unit = unit_settings()
    service = unit["Service"]
    assert "teleop" in one(service, "StateDirectory").split()
    assert one(service, "RuntimeDirectory") == "teleop"
    assert one(service, "RuntimeDirectoryMode") == "0750"
    assert one(service, "Group") == "teleop"
    assert one(service, "WorkingDirectory") == "/var/lib/teleop"
    assert "network-online.target" in one(unit["Unit"], "Wants").split()
    assert "network-online.target" in one(unit["Unit"], "After").split()
    assert "PrivateNetwork" not in service
    families = one(service, "RestrictAddressFamilies").split()
    assert {"AF_INET", "AF_INET6", "AF_UNIX"} <= set(families)


def test_unit_restarts_after_a_fault_into_halt() -> None:
    service = unit_settings()["Service"]
    exec_start = one(service, "ExecStart").split()
    assert exec_start[1:3] == ["run", "--start-halted"], exec_start
    assert one(service, "Restart") == "on-failure"
    assert "2" in one(service, "RestartPreventExitStatus").split()


def test_unit_keeps_realtime_priority() -> None:
    service = unit_settings()["Service"]
    assert int(one(service, "LimitRTPRIO")) >= 20
    assert service.get("RestrictRealtime", ["no"])[-1] in {"no", "false", "0"}
    for rules in service.get("SystemCallFilter", []):
        if rules.startswith("~"):
            assert "@resources" not in rules.split(), "sched_setscheduler is in @resources"


# -- lock files -------------------------------------------------------------------------------


def lock_pins(path: Path) -> dict[str, tuple[Version, int]]:
    """name -> (pinned version, number of hashes) of a pip-compile --generate-hashes file."""
    pins: dict[str, tuple[Version, int]] = {}
    text = path.read_text(encoding="utf-8")
    for block in re.split(r"\n(?=\S)", text):
        first = block.split("\n", 1)[0]
        if first.startswith(("#", "-")) or not first.strip():
            continue
        match = re.match(r"([A-Za-z0-9._-]+)==([^\s;\\]+)", first)
        assert match, f"{path.name}: not an exact pin: {first!r}"
        name = canonicalize_name(match[1])
        pins[name] = (Version(match[2]), len(re.findall(r"--hash=sha256:[0-9a-f]{64}", block)))
    return pins


def project() -> dict[str, list[str]]:
    with (ROOT / "pyproject.toml").open("rb") as fh:
        meta = tomllib.load(fh)
    deps: dict[str, list[str]] = {"": meta["project"]["dependencies"]}
    deps.update(meta["project"].get("optional-dependencies", {}))
    return deps


@pytest.mark.parametrize(
    ("lock", "groups"), [(RUNTIME_LOCK, ("",)), (TEST_LOCK, ("", "test"))], ids=["runtime", "test"]
)
def test_lock_pins_every_dependency_with_hashes(lock: Path, groups: tuple[str, ...]) -> None:
    pins = lock_pins(lock)
    assert pins, f"{lock.name} pins nothing"
    for name, (_, hashes) in pins.items():
        assert hashes, f"{lock.name}: {name} has no --hash"
    deps = project()
    for group in groups:
        for spec in deps[group]:
            req = Requirement(spec)
            name = canonicalize_name(req.name)
            assert name in pins, f"{lock.name} lacks {req.name} ({spec!r}): {RELOCK}"
            version = pins[name][0]
            assert req.specifier.contains(version, prereleases=True), (
                f"{lock.name} pins {name}=={version}, outside {spec!r}: {RELOCK}"
            )
    build = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    for spec in build["build-system"]["requires"]:
        assert canonicalize_name(Requirement(spec).name) in pins, (
            f"{lock.name} lacks the build requirement {spec!r} (--no-build-isolation): {RELOCK}"
        )


def test_locks_agree_on_shared_packages() -> None:
    runtime, test = lock_pins(RUNTIME_LOCK), lock_pins(TEST_LOCK)
    assert runtime.keys() <= test.keys(), sorted(runtime.keys() - test.keys())
    differing = {n: (runtime[n][0], test[n][0]) for n in runtime if runtime[n][0] != test[n][0]}
    assert not differing, f"the locks pin these differently: {differing}; {RELOCK}"
