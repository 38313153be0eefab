#!/bin/bash
# The same benchmarks/steps.py run on two commits, one after the other on this machine: BASE from a
# temporary git worktree (its own code and its own benchmark script), then the working tree.
#   bash benchmarks/commits.sh BASE [steps.py options]
#   bash benchmarks/commits.sh a1577e8 --steps student,kd --variants current --batches 1 --repeats 3
# Rows are printed under "== BASE" and "== HEAD"; the native kernel builds once per source version.
cd "$(dirname "$0")/.." || exit 1
base=${1:?usage: bash benchmarks/commits.sh BASE [steps.py options]}
shift
tree=$(mktemp -d /tmp/mambakd_base.XXXXXX)
trap 'git worktree remove --force "$tree" >/dev/null 2>&1; rm -rf "$tree"' EXIT
git worktree add -q --detach "$tree" "$base" || exit 1
export MAMBAKD_NO_PROGRESS=1
echo "== BASE $(git -C "$tree" log -1 --format='%h %s' | cut -c1-100)"
(cd "$tree" && PYTHONPATH="$tree" python benchmarks/steps.py "$@")
echo "== HEAD $(git log -1 --format='%h' HEAD)$(git diff --quiet HEAD -- mambakd_jax || echo ' + uncommitted changes')"
PYTHONPATH="$PWD" python benchmarks/steps.py "$@"
