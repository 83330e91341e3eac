"""JUnit XML reports (the format CI systems show: Jenkins, GitLab, GitHub
actions' test reporters), written with the standard library.

One ``<testsuite>`` per report, one ``<testcase>`` per ``Case``; a case
that failed carries ``<failure message=...>``, a skipped one ``<skipped>``.
``properties`` become ``<property name value>``; ``system_out`` is the text
the run printed.  Layout as in the widely used Jenkins/Ant schema
(testsuites > testsuite > properties, testcase, system-out).
"""

from __future__ import annotations

import socket
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

PASSED, FAILED, SKIPPED = "passed", "failed", "skipped"


@dataclass
class Case:
    classname: str
    name: str
    status: str = PASSED
    message: str = ""
    detail: str = ""
    time_s: float = 0.0


@dataclass
class Suite:
    name: str
    cases: list[Case] = field(default_factory=list)
    properties: dict = field(default_factory=dict)
    system_out: str = ""
    timestamp: float = field(default_factory=time.time)

    @property
    def failures(self) -> int:
        return sum(c.status == FAILED for c in self.cases)

    @property
    def skipped(self) -> int:
        return sum(c.status == SKIPPED for c in self.cases)


def to_xml(suite: Suite) -> bytes:
    total = sum(c.time_s for c in suite.cases)
    root = ET.Element("testsuites", name=suite.name, tests=str(len(suite.cases)), failures=str(suite.failures),
                      errors="0", skipped=str(suite.skipped), time=f"{total:.3f}")
    ts = ET.SubElement(root, "testsuite", name=suite.name, tests=str(len(suite.cases)),
                       failures=str(suite.failures), errors="0", skipped=str(suite.skipped), time=f"{total:.3f}",
                       timestamp=time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(suite.timestamp)),
                       hostname=socket.gethostname())
    if suite.properties:
        props = ET.SubElement(ts, "properties")
        for k, v in suite.properties.items():
            ET.SubElement(props, "property", name=str(k), value="" if v is None else str(v))
    for c in suite.cases:
        tc = ET.SubElement(ts, "testcase", classname=c.classname, name=c.name, time=f"{c.time_s:.3f}")
        if c.status == FAILED:
            f = ET.SubElement(tc, "failure", message=c.message, type="ExpectationFailed")
            f.text = c.detail or c.message
        elif c.status == SKIPPED:
            ET.SubElement(tc, "skipped", message=c.message)
        elif c.detail:
            out = ET.SubElement(tc, "system-out")
            out.text = c.detail
    if suite.system_out:
        so = ET.SubElement(ts, "system-out")
        so.text = suite.system_out
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def write(suite: Suite, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(to_xml(suite))
    return p
