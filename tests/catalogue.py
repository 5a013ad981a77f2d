"""The bad-input catalogue's counts (docs/robustness.md): how many distinct bad inputs the fault
tests hold, and how many of their checks pass now.

    .venv/bin/python tests/catalogue.py

It counts tests/test_faults.py's CATALOGUE and tests/test_bad_input.py's CASES, then runs the
tests that feed them bad input (each: exit code 2, one line naming the field and the fix, no
file changed) and prints the passed / failed checks of each file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
# the tests of test_faults.py that run its CATALOGUE (the others are kill -9, locks, processes)
FAULT_TESTS = ("test_bad_option_value", "test_bad_command_line", "test_sizes_beyond_the_caps",
               "test_hostile_dataset", "test_legal_dataset_variants", "test_from_arrays_and_train_refuse",
               "test_damaged_run", "test_damaged_or_mismatched_resume", "test_damaged_results_folder",
               "test_path_the_os_or_lga_refuses")


class Count:
    """A pytest plugin counting the outcome of each test's call, by file."""

    def __init__(self) -> None:
        self.outcomes: dict[str, dict[str, int]] = {}

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
            by_file = self.outcomes.setdefault(report.nodeid.split("::")[0], {})
            by_file[report.outcome] = by_file.get(report.outcome, 0) + 1


def main() -> int:
    sys.path.insert(0, str(HERE))
    import test_bad_input
    import test_faults

    count = Count()
    select = f"({' or '.join((*FAULT_TESTS, 'test_bad_input'))}) and not test_every_case_is_listed_once"
    code = pytest.main(["-q", "-p", "no:cacheprovider", str(HERE / "test_faults.py"),
                        str(HERE / "test_bad_input.py"), "-k", select], plugins=[count])
    faults = set(test_faults.CATALOGUE)  # filled as the tests run (some entries are added by a test)
    print(f"tests/test_faults.py: {len(faults)} distinct bad inputs in CATALOGUE")
    print(f"tests/test_bad_input.py: {len(set(test_bad_input.CASES))} distinct bad inputs in CASES")
    for path, outcomes in sorted(count.outcomes.items()):
        total = sum(outcomes.values())
        print(f"{path}: {outcomes.get('passed', 0)} of {total} checks passed"
              + "".join(f", {n} {k}" for k, n in sorted(outcomes.items()) if k != "passed"))
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
