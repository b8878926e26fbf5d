#!/usr/bin/env bash
# The mutation check of docs/testing.md: mutmut ([tool.mutmut] in pyproject.toml) on a copy of the
# tree in a temporary folder, so the working tree is never touched.  Not part of CI.
#
#   tests/mutation/run_mutmut.sh [WORKDIR] [MUTANT_GLOB ...]
#
# WORKDIR (default: a new /tmp/phev_ocp_mutation.XXXXXX) holds a snapshot of the tree and mutmut's
# state: a second run in the same folder resumes on the same snapshot and only runs the mutants of
# the selection not checked yet (mutmut itself re-runs every mutant it is named).  MUTANT_GLOBs select mutants, e.g.
# 'phev_ocp.results.*'; by default the modules of docs/testing.md.  Environment:
# MUTMUT_WALL (default 40m) caps the wall time, MUTMUT_CHILDREN (default 1) the parallel mutants,
# MUTMUT_SAMPLE (a fraction, e.g. 0.1) runs a stratified random sample of the default selection
# (tests/mutation/sample.py, seed MUTMUT_SEED, default 21) instead of all of it; MUTMUT_NICE (default
# 19) is the niceness.
# The run is niced; the numba kernels run as plain Python (NUMBA_DISABLE_JIT=1) so that mutmut's
# trampolines can reach inside them, and without a C compiler (the CasADi VM).
set -uo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
work=${1:-$(mktemp -d /tmp/phev_ocp_mutation.XXXXXX)}
shift || true
mkdir -p "$work"
resume=0
if [ -d "$work/mutants" ]; then
    echo "resuming the run in $work (its snapshot of the tree is kept; a new folder takes a new one)"
    resume=1
else
    for d in phev_ocp tests problems cycles solvers; do
        cp -r "$repo/$d" "$work/$d"
    done
    cp "$repo/pyproject.toml" "$work/"
    find "$work" -name __pycache__ -type d -prune -exec rm -rf {} +
    find "$work" \( -name '*.nbi' -o -name '*.nbc' \) -delete
fi
mutmut=mutmut
[ -x "$repo/.venv/bin/mutmut" ] && mutmut="$repo/.venv/bin/mutmut" && export PATH="$repo/.venv/bin:$PATH"
mutmut=$(command -v "$mutmut") || { echo "mutmut is not installed: pip install -e .[mutation]"; exit 2; }
if [ $# -eq 0 ]; then
    set -- 'phev_ocp.models.*' 'phev_ocp.results.*' 'phev_ocp.closed_loop.x_soc_corrected_fuel__mutmut_*' \
           'phev_ocp.methods.dp.kernels.*' 'phev_ocp.methods.dp.value.*' \
           'phev_ocp.methods.dp.solver.xǁDPSolverǁ_backward__mutmut_*'
fi
cd "$work" || exit 1
export NUMBA_DISABLE_JIT=1 PHEV_OCP_CACHE="$work/cache" MPLBACKEND=Agg PHEV_OCP_FAST_FIRST=1 PHEV_OCP_MUTATION=1
echo "mutation run in $work (log: $work/run.log)"
# without a C compiler (CC and PATH below) the DP tabulates in the CasADi VM (the same numbers,
# tests/test_codegen.py), so a mutant of the model does not cost a compilation of the tabulation
run() {
    nice -n "${MUTMUT_NICE:-19}" env CC=no-such-compiler PATH="$(dirname "$mutmut")" "$(command -v timeout)" --signal=INT \
        "${MUTMUT_WALL:-40m}" "$mutmut" run --max-children "${MUTMUT_CHILDREN:-1}" "$@" >> "$work/run.log" 2>&1
}
if [ -n "${MUTMUT_SAMPLE:-}" ]; then
    # mutmut generates the mutants (and its test statistics) on a run that selects none of them
    [ -d "$work/mutants" ] || run 'phev_ocp.no_such_module.*'
    "$mutmut" results --all true 2>/dev/null \
        | python "$repo/tests/mutation/sample.py" --fraction "$MUTMUT_SAMPLE" --seed "${MUTMUT_SEED:-21}" \
        > "$work/sample.txt" || exit 2
    echo "sample: $(wc -l < "$work/sample.txt") mutants ($work/sample.txt)"
    mapfile -t names < "$work/sample.txt"
    set -- "${names[@]}"
fi
if [ "$resume" = 1 ]; then
    # only what is not checked yet: mutmut re-runs every mutant it is given, checked or not
    selection=("$@")
    [ -n "${MUTMUT_SAMPLE:-}" ] && selection=('*')
    "$mutmut" results --all true 2>/dev/null \
        | python "$repo/tests/mutation/sample.py" --fraction 1 --pending --globs "${selection[@]}" \
        > "$work/pending.txt" || exit 2
    if [ -n "${MUTMUT_SAMPLE:-}" ]; then  # the sample's pending mutants only (none is a valid answer)
        grep -Fxf "$work/sample.txt" "$work/pending.txt" > "$work/pending.tmp" || true
        mv "$work/pending.tmp" "$work/pending.txt"
    fi
    echo "not checked yet: $(grep -c . "$work/pending.txt") mutants"
    mapfile -t names < "$work/pending.txt"
    [ ${#names[@]} -eq 0 ] && names=('phev_ocp.no_such_module.*')
    set -- "${names[@]}"
fi
run "$@"
echo "mutmut exit $?"
"$mutmut" results --all true > "$work/results_all.txt" 2>/dev/null
if [ -n "${MUTMUT_SAMPLE:-}" ]; then  # the sample's lines only
    awk -F': ' 'NR==FNR {s[$1]; next} {n = $1; gsub(/^ +/, "", n); if (n in s) print}' \
        "$work/sample.txt" "$work/results_all.txt" > "$work/results.txt"
else
    cp "$work/results_all.txt" "$work/results.txt"
fi
awk -F': ' '{print $2}' "$work/results.txt" | sort | uniq -c
grep -v -e ': killed' -e ': not checked' "$work/results.txt"
