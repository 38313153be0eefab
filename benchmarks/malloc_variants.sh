#!/bin/bash
# One process per glibc malloc variant (GLIBC_TUNABLES): compile time, step time (best of 3), system
# time and minor page faults of one demo train step, from an empty XLA cache, through
# `benchmarks/steps.py --child`. "full" is what mambakd_jax/hostmem.py sets; "default" is glibc's malloc.
#   bash benchmarks/malloc_variants.sh
#   ORDER="full default" STEP=kd bash benchmarks/malloc_variants.sh      (STEP: student | kd | teacher)
cd "$(dirname "$0")/.." || exit 1
LOG_DIR=${LOG_DIR:-/tmp}
NEVER_TRIM="glibc.malloc.trim_threshold=68719476736"
declare -A V
V[default]=""
V[full]="glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:$NEVER_TRIM:glibc.malloc.hugetlb=1"
V[nohuge]="glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:$NEVER_TRIM"
V[arena2]="glibc.malloc.arena_max=2:glibc.malloc.mmap_max=0:$NEVER_TRIM:glibc.malloc.hugetlb=1"
V[noarena]="glibc.malloc.mmap_max=0:$NEVER_TRIM:glibc.malloc.hugetlb=1"
V[hugeonly]="glibc.malloc.hugetlb=1"
STEP=${STEP:-student}
for name in ${ORDER:-default full nohuge arena2 noarena hugeonly}; do
  t=${V[$name]}
  if [ -z "$t" ]; then envs="MAMBAKD_MALLOC_TUNABLES=0"; else envs="GLIBC_TUNABLES=$t"; fi
  err="$LOG_DIR/malloc_$STEP.$name.err"
  echo "$(date +%T) START $name $t"
  env -u GLIBC_TUNABLES $envs MAMBAKD_XLA_CACHE= MAMBAKD_NO_PROGRESS=1 \
    /usr/bin/time -f "TIME wall %e user %U sys %S maxrss_kb %M minflt %R" \
    python benchmarks/steps.py --child "$STEP:current" --scale demo --student student_h --batches 1 --repeats 3 \
      --workdir /tmp/mambakd_bench_steps 2>"$err" \
    | grep RESULT | python -c "import json,sys; r=json.loads(sys.stdin.read()[7:]); print('$name', 'step', r['step_s'], 'compile', r['compile_s_max'], 'rss', r['peak_rss_gb'], 'sys', r['sys_s'], 'faults', r['minor_faults'], r['glibc_tunables'])"
  grep TIME "$err"
done
echo "$(date +%T) DONE"
