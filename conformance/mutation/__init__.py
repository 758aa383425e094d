"""Mutation testing of the reference against the conformance suite.

`cosmic-ray` mutates the constants of `reference/` (numbers, comparison boundaries, +-1 offsets,
signs of literals); every mutant is tested by the golden cases alone (``CONFORMANCE_PORT=reference``:
the reference against its stored outputs), and only by the golden and bad-input tests that run the
mutated function (`select`). ``bash conformance/mutation/run.sh`` reproduces the run;
`conformance/results/mutation.md` is its report.

- `trace`: the pytest plugin that records which golden tests run which function of `reference/`.
- `restrict`: the filter that keeps the constants of the contract and skips the rest.
- `select`: cosmic-ray's test command, one mutant's tests.
- `report`: the numbers and the survivors, for `mutation.md`.
"""
