#!/usr/bin/env bash
# Regenerates the hash-pinned lock files from pyproject.toml (run after changing a dependency):
#   requirements.lock       the runtime dependencies, plus the build backend (setuptools, wheel)
#                           so the image can build the project with --no-build-isolation
#   requirements-test.lock  the same plus the [test] extra, for CI
# Both are resolved for CPython 3.11 on Linux against pip's default index alone, whatever pip.conf
# or PIP_FIND_LINKS say on this machine, so a lock never names a local wheel directory or mirror.
# Existing pins are kept unless pyproject.toml no longer allows them; to move every pin to the
# newest allowed release pass --upgrade (it is handed to pip-compile).
set -euo pipefail
cd "$(dirname "$0")/.."
tools=$(mktemp -d)
trap 'rm -rf "$tools"' EXIT
python3 -m venv "$tools/venv"
export PIP_CONFIG_FILE=/dev/null
unset PIP_FIND_LINKS PIP_EXTRA_INDEX_URL PIP_INDEX_URL PIP_CONSTRAINT
"$tools/venv/bin/pip" install --quiet 'pip-tools==7.*'
compile() {
    "$tools/venv/bin/pip-compile" --quiet --generate-hashes --allow-unsafe --strip-extras \
        --no-emit-index-url --no-emit-find-links "$@"
}
compile --all-build-deps --output-file requirements.lock "${@}" pyproject.toml
compile --all-build-deps --extra test --output-file requirements-test.lock "${@}" pyproject.toml
