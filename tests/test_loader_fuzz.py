"""Fuzz: mutated scenario files never crash or hang the loader, and every rejection names what.

Seeded mutants of the built-in files (tests/scenario_mutants.py) and the hand-made special files
go through ``load_scenario``; those it accepts, of the scenarios without URDF robots, through
``build`` (what ``coopmpc check`` runs). The only exception allowed is ScenarioError, whose
message names the file and, for a field, the field. A load that does not end within a minute
is a hang (a detector, not a speed limit: ``benchmarks/loader_fuzz.py`` measures the speed).
"""

from __future__ import annotations

import re
import signal
from contextlib import contextmanager

import pytest
from scenario_mutants import mutants, special_files

from coopmpc import build
from coopmpc.scenario import Scenario, ScenarioError, load_scenario

BUILDABLE = ("paper-1", "paper-2")


@contextmanager
def hang_detector(seconds: int = 60):
    def hung(signum, frame):
        raise TimeoutError(f"still loading after {seconds} s")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


FIELD_ROOTS = set(Scenario.model_fields) | {"initial", "desired", "agent"}


def assert_names_what(message: str, path) -> None:
    """The message names the file, and each of its lines starts with the field it is about."""
    assert str(path) in message, f"the rejection does not name the file:\n{message}"
    lines = message.splitlines()
    if lines[0].endswith("is invalid:"):
        for line in lines[1:]:
            root = re.split(r"[.\[: ]", line.strip(), maxsplit=1)[0]
            misspelt = "not a field" in line or "not fields here" in line  # names the unknown key itself
            whole = line.strip().startswith("the file ")  # a limit of the whole file
            assert root in FIELD_ROOTS or misspelt or whole, f"a rejection line names no field:\n{message}"


def check_file(tmp_path, label: str, content: bytes) -> str:
    path = tmp_path / "mutant.yaml"
    path.write_bytes(content)
    with hang_detector():
        try:
            scenario = load_scenario(path)
        except ScenarioError as e:
            assert_names_what(str(e), path)
            return "rejected"
        if label.split(":")[0] in BUILDABLE:
            try:
                build(scenario)
            except ScenarioError as e:
                assert scenario.name in str(e)
                return "rejected by build"
    return "accepted"


CASES = list(mutants(300, seed=14, names=("paper-1", "paper-2", "ground-4-3d", "aerial-2-bar")))


@pytest.mark.parametrize("label, content", CASES, ids=[f"m{k}" for k in range(len(CASES))])
def test_a_mutant_is_accepted_or_rejected_by_name(tmp_path, label, content):
    check_file(tmp_path, label, content)


@pytest.mark.parametrize("label, content", special_files(), ids=[s[0] for s in special_files()])
def test_a_special_file_is_rejected_by_name(tmp_path, label, content):
    outcome = check_file(tmp_path, "paper-1:" + label, content)
    assert outcome != "accepted", label
