#!/usr/bin/env bash
# Regenerate requirements.lock: every dependency of pyproject.toml (the test extras included)
# pinned to one version with the hashes of its files, for Python 3.11 on Linux x86-64.
# Run it after changing a dependency in pyproject.toml, and commit both files:
#   bash tools/lock.sh
# pyproject.toml keeps the ranges (for those who install whyfail as a library); the README's
# set-up commands and .ci/run install from the lock. Upgrading every pin to the newest
# release the ranges allow: bash tools/lock.sh --upgrade
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .lock-venv
trap 'rm -rf .lock-venv' EXIT
.lock-venv/bin/python -m pip install -q --upgrade pip 'pip-tools==7.6.*'
# This machine's pip configuration (extra indexes, local wheel folders) stays out of the lock.
.lock-venv/bin/python -m piptools compile -q --generate-hashes --extra test --strip-extras \
    --no-emit-index-url --no-emit-find-links --no-emit-trusted-host \
    --output-file requirements.lock "$@" pyproject.toml
