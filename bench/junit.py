"""JUnit XML of a results document, so that CI systems show a campaign's verdict natively: one
test case per limit check (campaign limits and run-validity checks), a failure for each check
that failed with its value, an error for a test that could not be run or measured."""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

from bench.results import LimitCheck, ResultsDocument, TestResult


def junit_tree(document: ResultsDocument) -> ET.ElementTree:
    suites = ET.Element("testsuites", name="afc-bench")
    suite = ET.SubElement(suites, "testsuite", name=document.campaign.name)
    properties = ET.SubElement(suite, "properties")
    obc = document.obc
    for name, text in (
        ("obc", f"{obc.firmware} {obc.firmware_version}"),
        ("protocol", obc.protocol),
        ("emulated", "unknown" if obc.emulated is None else str(obc.emulated).lower()),
        ("lockstep", str(obc.lockstep).lower()),
        ("config_hash_end", document.config_hash_end or ""),
        ("session", document.session or ""),
        ("software_version", document.software_version),
    ):
        ET.SubElement(properties, "property", name=name, value=text)
    counts = {"tests": 0, "failures": 0, "errors": 0}
    for test in document.tests:
        classname = _classname(document, test)
        if test.error is not None:
            case = ET.SubElement(suite, "testcase", classname=classname, name="run")
            error = ET.SubElement(case, "error", message=test.error, type="test error")
            error.text = test.error
            counts["tests"] += 1
            counts["errors"] += 1
        for check in test.limits:
            _case(suite, classname, check, counts)
    if document.aborted:
        case = ET.SubElement(suite, "testcase", classname=document.campaign.name, name="campaign")
        ET.SubElement(case, "error", message=document.aborted, type="campaign aborted")
        counts["tests"] += 1
        counts["errors"] += 1
    for element in (suites, suite):
        for key, value in counts.items():
            element.set(key, str(value))
    ET.indent(suites)
    return ET.ElementTree(suites)


def _classname(document: ResultsDocument, test: TestResult) -> str:
    parts = [document.campaign.name, test.name]
    if test.controller:
        parts.append(test.controller)
    name = ".".join(part.replace(".", "_") for part in parts)
    return name + (f"#{test.repetition}" if test.repetition > 1 else "")


def _case(suite: ET.Element, classname: str, check: LimitCheck, counts: dict[str, int]) -> None:
    name = check.limit if not check.controller else f"{check.controller}: {check.limit}"
    case = ET.SubElement(suite, "testcase", classname=classname, name=name)
    counts["tests"] += 1
    value = (
        "undefined" if check.value is None or not math.isfinite(check.value) else f"{check.value:g}"
    )
    if not check.passed:
        counts["failures"] += 1
        failure = ET.SubElement(case, "failure", message=f"{name}: value {value}", type="limit")
        failure.text = f"{check.limit}\nvalue: {value}" + (f"\n{check.note}" if check.note else "")
    else:
        ET.SubElement(case, "system-out").text = f"value: {value}" + (
            f" ({check.note})" if check.note else ""
        )


def write_junit(document: ResultsDocument, path: Path) -> None:
    """Write atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    junit_tree(document).write(temporary, encoding="utf-8", xml_declaration=True)
    os.replace(temporary, path)
