"""How a dataset cuts the hosts' drives into scenes or logs: shared by both writers."""

from __future__ import annotations

from dataclasses import dataclass

from pipelines.sample.city import HostDrive


@dataclass(frozen=True)
class Span:
    """A stretch of one host's drive that becomes a scene (Lyft) or a log (nuPlan)."""

    host: int  # index into SimulatedCity.hosts
    agent_index: int  # the host vehicle's agent index in the tracks
    start_s: float
    end_s: float


def cut_spans(hosts: tuple[HostDrive, ...], count: int, length_s: float) -> list[Span]:
    """Deal ``count`` consecutive spans of ``length_s`` seconds round-robin over the hosts.

    Span k goes to host k % H and is the (k // H)-th span of that host's drive, so spans of one host never
    overlap and every host is used before any is used twice.
    """
    spans = []
    for k in range(count):
        h = k % len(hosts)
        drive = hosts[h]
        start = drive.start_s + (k // len(hosts)) * length_s
        if start + length_s > drive.end_s + 1e-9:
            raise ValueError(f"host {h} drive [{drive.start_s}, {drive.end_s}] s is too short for span {k}")
        spans.append(Span(h, drive.agent_index, start, start + length_s))
    return spans
