#!/usr/bin/env bash
# Gate a candidate policy on the safety specs; with COMMIT=1, commit the counterexamples it added.
#
# Run from the repository root (where the ini file is, so the store is .policysafety/ there).
#   POLICY  the candidate policy (default candidate.zip)
#   SPECS   the spec files or folders (default tests/safety)
#   COMMIT  1: commit what the run added to .policysafety/ (only new entries: a run that only
#           replays stored counterexamples leaves the store unchanged); PUSH=1 also pushes
# Extra arguments go to pytest (e.g. -n 2, --safety-budget=50). The exit status is pytest's.
set -uo pipefail

policy="${POLICY:-candidate.zip}"
status=0
python -m pytest ${SPECS:-tests/safety} --policy="$policy" \
    --safety-report=safety-report.json --safety-artifacts=safety-artifacts --junitxml=junit.xml \
    "$@" || status=$?

if [ "${COMMIT:-0}" = 1 ] && [ -d .policysafety ]; then
    git add .policysafety
    if ! git diff --cached --quiet -- .policysafety; then
        git -c user.name="${GIT_NAME:-github-actions[bot]}" \
            -c user.email="${GIT_EMAIL:-41898282+github-actions[bot]@users.noreply.github.com}" \
            commit -q -m "Counterexamples found for $policy" -- .policysafety || exit 1
        echo "policy-gate: committed the new counterexamples in .policysafety/"
        if [ "${PUSH:-0}" = 1 ]; then
            git push -q || exit 1
        fi
    else
        echo "policy-gate: no new counterexamples; the store is unchanged"
    fi
fi
exit "$status"
