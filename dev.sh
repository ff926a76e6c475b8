#!/usr/bin/env bash
# One entry point for a fresh machine: creates .venv (pinned, requirements/ci.txt) if it is
# missing or stale, then runs what was asked.
#   ./dev.sh run  [zenpref run options]   set up, then run the main job
#   ./dev.sh test [pytest options]        set up, then lint and run the test suite
#   ./dev.sh zenpref ARGS...              set up, then any zenpref command
set -euo pipefail
cd "$(dirname "$0")"

ensure_venv() {
    local stamp=.venv/.zenpref-stamp want
    want=$(cat requirements/ci.txt pyproject.toml | sha256sum | cut -d' ' -f1)
    if [ -x .venv/bin/python ] && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ]; then
        return
    fi
    echo "dev.sh: setting up .venv (pinned environment, about a minute)" >&2
    python3 -m venv .venv
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -r requirements/ci.txt
    .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-deps -e .
    echo "$want" >"$stamp"
}

# Debian packages: Mesa's EGL for offscreen MuJoCo rendering (the human oracle's clips), and
# for the tests Chromium with its driver (the labelling page's browser test) and a one-node
# SLURM cluster (deploy/slurm/local-cluster.sh: the batch script and `sweep --slurm` run for real).
RENDER_DEBS="libegl1 libgl1-mesa-dri"
TEST_DEBS="chromium chromium-driver slurmctld slurmd slurm-client munge"

ensure_debs() {
    local missing=() pkg
    for pkg in "$@"; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
    done
    [ ${#missing[@]} -eq 0 ] && return
    local sudo=""
    if [ "$(id -u)" -ne 0 ]; then
        if command -v sudo >/dev/null; then sudo="sudo"; else
            echo "dev.sh: please install the Debian packages: ${missing[*]}" >&2
            return
        fi
    fi
    echo "dev.sh: installing Debian packages: ${missing[*]}" >&2
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
    run)
        ensure_venv
        exec .venv/bin/zenpref run "$@"
        ;;
    test)
        # shellcheck disable=SC2086
        ensure_debs $RENDER_DEBS $TEST_DEBS
        ensure_venv
        .venv/bin/ruff check .
        exec .venv/bin/python -m pytest "$@"
        ;;
    zenpref)
        ensure_venv
        exec .venv/bin/zenpref "$@"
        ;;
    *)
        echo "usage: ./dev.sh run [options] | ./dev.sh test [pytest options] | ./dev.sh zenpref ARGS" >&2
        exit 2
        ;;
esac
