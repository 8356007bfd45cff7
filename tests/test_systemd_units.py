"""The systemd units: required directives, hardening, and what systemd-analyze says of them.

The structural checks read the unit files directly. The systemd-analyze checks
(verify clean, exposure <= 2.0) use tools/check-units' throwaway root and are
skipped, with the reason, where systemd-analyze is not installed.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import shlex
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
UNIT_DIR = REPO / "systemd"
CHECK_UNITS = REPO / "tools" / "check-units"
MAX_EXPOSURE = 2.0


def _load_check_units() -> ModuleType:
    """Import tools/check-units (a script without .py) to share its parser and root builder."""
    name = "rtrate_tools_check_units"
    loader = importlib.machinery.SourceFileLoader(name, str(CHECK_UNITS))
    spec = importlib.util.spec_from_loader(name, loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up here
    loader.exec_module(module)
    return module


check_units = _load_check_units()
Sections = dict[str, list[tuple[str, str]]]


def _read(name: str) -> Sections:
    sections: Sections = check_units.parse_unit((UNIT_DIR / name).read_text())
    return sections


def _values(sections: Sections, section: str, key: str) -> list[str]:
    return [value for k, value in sections.get(section, []) if k == key]


def _last(sections: Sections, section: str, key: str) -> str | None:
    """The effective value of a single-valued key: its last assignment."""
    values = _values(sections, section, key)
    return values[-1] if values else None


UNITS = ["rtrate.service", "rtrate@.service"]

# Single-valued [Service] settings both units must carry, with their value.
REQUIRED = {
    "Type": "notify",
    "NotifyAccess": "main",
    "WatchdogSec": "2s",
    "Restart": "on-failure",
    "RestartSec": "1s",
    "RestartPreventExitStatus": "78",
    "TimeoutStopSec": "3s",
    "ExecReload": """/bin/sh -c 'kill -HUP "$$MAINPID"'""",
    "TimeoutStartSec": "60s",
    "DynamicUser": "yes",
    "CapabilityBoundingSet": "",
    "AmbientCapabilities": "",
    "NoNewPrivileges": "yes",
    "UMask": "0077",
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "PrivateDevices": "yes",
    "PrivateMounts": "yes",
    "DevicePolicy": "closed",
    "ProtectProc": "invisible",
    "ProcSubset": "pid",
    "ProtectKernelTunables": "yes",
    "ProtectKernelModules": "yes",
    "ProtectKernelLogs": "yes",
    "ProtectControlGroups": "yes",
    "ProtectClock": "yes",
    "ProtectHostname": "yes",
    "LockPersonality": "yes",
    "MemoryDenyWriteExecute": "yes",
    "RestrictNamespaces": "yes",
    "RestrictRealtime": "yes",
    "RestrictSUIDSGID": "yes",
    "RemoveIPC": "yes",
    "SystemCallArchitectures": "native",
    "SystemCallErrorNumber": "EPERM",
    "IPAddressDeny": "any",
}


# -- the parser --------------------------------------------------------------------


def test_parser_keeps_repeated_keys_empty_values_and_continuations() -> None:
    text = (
        "# comment\n[Service]\n; other comment\nSystemCallFilter=@system-service\n"
        "SystemCallFilter=~@privileged \\\n  @resources\nCapabilityBoundingSet=\n"
    )
    assert check_units.parse_unit(text) == {
        "Service": [
            ("SystemCallFilter", "@system-service"),
            ("SystemCallFilter", "~@privileged @resources"),
            ("CapabilityBoundingSet", ""),
        ]
    }


def test_parser_rejects_a_key_outside_a_section() -> None:
    with pytest.raises(ValueError, match="line 1"):
        check_units.parse_unit("Type=notify\n")


# -- structure of the two units -----------------------------------------------------


@pytest.mark.parametrize("name", UNITS)
@pytest.mark.parametrize(("key", "expected"), sorted(REQUIRED.items()))
def test_required_service_setting(name: str, key: str, expected: str) -> None:
    assert _last(_read(name), "Service", key) == expected


@pytest.mark.parametrize("name", UNITS)
def test_private_network_is_not_set(name: str) -> None:
    # AF_CAN sockets exist only in the host network namespace: PrivateNetwork hides can0.
    assert _last(_read(name), "Service", "PrivateNetwork") in (None, "no")


@pytest.mark.parametrize("name", UNITS)
def test_address_families_are_can_unix_netlink(name: str) -> None:
    values = _values(_read(name), "Service", "RestrictAddressFamilies")
    assert len(values) == 1
    assert set(values[0].split()) == {"AF_CAN", "AF_UNIX", "AF_NETLINK"}


@pytest.mark.parametrize("name", UNITS)
def test_system_call_filter_is_system_service_minus_privileged_and_resources(name: str) -> None:
    filters = _values(_read(name), "Service", "SystemCallFilter")
    assert filters[0] == "@system-service"  # the first one makes it an allow list
    removed = {group for value in filters[1:] for group in value.lstrip("~").split()}
    assert all(value.startswith("~") for value in filters[1:])
    assert {"@privileged", "@resources"} <= removed


def test_service_exec_start() -> None:
    assert _last(_read("rtrate.service"), "Service", "ExecStart") == (
        "/opt/rtrate/venv/bin/rtrate run --config /etc/rtrate/rtrate.yaml"
    )


def test_template_passes_the_instance_as_channel() -> None:
    template = _read("rtrate@.service")
    assert _last(template, "Service", "ExecStart") == (
        "/opt/rtrate/venv/bin/rtrate run --config /etc/rtrate/rtrate.yaml --channel %I"
    )
    assert _last(template, "Unit", "BindsTo") == "sys-subsystem-net-devices-%i.device"
    assert "sys-subsystem-net-devices-%i.device" in _last(template, "Unit", "After").split()
    assert _last(template, "Unit", "Conflicts") == "rtrate.service"
    assert _last(template, "Install", "DefaultInstance") == "can0"


def test_both_units_share_one_hardening_set() -> None:
    per_instance = {"ExecStart", "SyslogIdentifier"}

    def service(name: str) -> list[tuple[str, str]]:
        return [(k, v) for k, v in _read(name)["Service"] if k not in per_instance]

    assert service("rtrate.service") == service("rtrate@.service")


def _exec_argv(value: str) -> list[str]:
    """An Exec*= line as systemd runs it: quoted words, ``$$`` a literal ``$``.

    Only what the units use; a ``$VAR`` or ``${VAR}`` systemd would expand fails the test.
    """
    words = shlex.split(value)
    for word in words:
        assert "$" not in word.replace("$$", ""), f"systemd would expand {word!r}"
    return [word.replace("$$", "$") for word in words]


@pytest.mark.parametrize("name", UNITS)
def test_exec_reload_sends_sighup_without_procps_or_path(name: str, tmp_path: Path) -> None:
    # Debian minbase has no /bin/kill (procps); the command may only use /bin/sh, which
    # is essential, and its builtin kill. systemd puts MAINPID into its environment.
    argv = _exec_argv(_last(_read(name), "Service", "ExecReload") or "")
    assert argv[0] == "/bin/sh"
    with subprocess.Popen(
            [sys.executable, "-c", ("import signal, sys, time\n"
             "signal.signal(signal.SIGHUP, lambda *_: sys.exit(42))\n"
             "print('ready', flush=True)\ntime.sleep(60)\n")],
            stdout=subprocess.PIPE, text=True) as child:
        try:
            assert child.stdout is not None and child.stdout.readline() == "ready\n"
            done = subprocess.run(argv, env={"MAINPID": str(child.pid), "PATH": str(tmp_path)},
                                  capture_output=True, text=True, timeout=30, check=False)
            assert done.returncode == 0, done.stderr
            assert child.wait(timeout=30) == 42
        finally:
            if child.poll() is None:
                child.kill()


@pytest.mark.parametrize("name", UNITS)
def test_units_install_into_multi_user(name: str) -> None:
    assert "multi-user.target" in (_last(_read(name), "Install", "WantedBy") or "").split()


def test_template_restarts_when_its_interface_reappears() -> None:
    wanted_by = _last(_read("rtrate@.service"), "Install", "WantedBy") or ""
    assert "sys-subsystem-net-devices-%i.device" in wanted_by.split()


# -- the real-time drop-in -------------------------------------------------------------


def test_realtime_drop_in_sets_fifo_and_lifts_restrict_realtime() -> None:
    drop_in = _read("rtrate-realtime.conf")
    assert set(drop_in) == {"Service"}
    assert _last(drop_in, "Service", "CPUSchedulingPolicy") == "fifo"
    assert 1 <= int(_last(drop_in, "Service", "CPUSchedulingPriority") or "0") <= 99
    assert _last(drop_in, "Service", "RestrictRealtime") == "no"
    assert _last(drop_in, "Service", "CPUSchedulingResetOnFork") in (None, "no")


def test_realtime_drop_in_adds_to_the_filter_without_resetting_it() -> None:
    filters = _values(_read("rtrate-realtime.conf"), "Service", "SystemCallFilter")
    # "SystemCallFilter=" would drop the whole filter; "~..." would remove calls.
    assert filters and all(value and not value.startswith("~") for value in filters)
    assert "sched_setscheduler" in {name for value in filters for name in value.split()}


# -- the network example ------------------------------------------------------------------

NETWORKD = [Path("/usr/lib/systemd/systemd-networkd"), Path("/lib/systemd/systemd-networkd")]


def test_can0_network_sets_bitrate_and_bus_off_restart() -> None:
    network = _read("80-can0.network")
    assert _last(network, "Match", "Name") == "can0"
    assert _last(network, "CAN", "BitRate") in ("125K", "250K", "500K", "1M")
    assert _last(network, "CAN", "RestartSec") not in (None, "", "0", "infinity")
    assert _last(network, "Link", "RequiredForOnline") == "no"


def test_can0_network_uses_only_keys_networkd_knows() -> None:
    # networkd has no verify command; its gperf key table ("CAN.BitRate\0") is in the binary.
    binary = next((path for path in NETWORKD if path.exists()), None)
    if binary is None:
        pytest.skip("systemd-networkd is not installed, cannot check the .network keys")
    table = binary.read_bytes()
    for section, entries in _read("80-can0.network").items():
        for key, _value in entries:
            assert f"{section}.{key}\0".encode() in table, f"[{section}] {key}= unknown to networkd"


# -- systemd-analyze ----------------------------------------------------------------------

ANALYZE = check_units.find_analyze()
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze is not installed (Debian: apt-get install systemd)"
)


@needs_analyze
@pytest.mark.parametrize("with_realtime", [False, True], ids=["plain", "realtime"])
def test_verify_is_clean(with_realtime: bool) -> None:
    with check_units.unit_root(with_realtime=with_realtime) as root:
        clean, output = check_units.verify(
            ANALYZE, root, ["rtrate.service", "rtrate@.service", "rtrate@can0.service"]
        )
    assert clean, output


@needs_analyze
def test_verify_reports_a_misspelt_key(tmp_path: Path) -> None:
    """The 'clean' check is not vacuous: verify exits 0 on unknown keys, but prints them."""
    unit_dir = tmp_path / "units"
    shutil.copytree(UNIT_DIR, unit_dir)
    service = unit_dir / "rtrate.service"
    service.write_text(service.read_text().replace("ProtectClock=yes", "ProtectClocks=yes"))
    with check_units.unit_root(unit_dir) as root:
        clean, output = check_units.verify(ANALYZE, root, ["rtrate.service"])
    assert not clean
    assert "ProtectClocks" in output


@needs_analyze
@pytest.mark.parametrize("case", check_units.CASES, ids=lambda case: case.label)
def test_exposure_is_at_most_2_0(case: Any) -> None:
    with check_units.unit_root(with_realtime=case.with_realtime) as root:
        score, table = check_units.exposure(ANALYZE, root, case.unit)
    assert score is not None, table
    assert score <= MAX_EXPOSURE, table


@needs_analyze
def test_realtime_drop_in_costs_exposure() -> None:
    scores = {}
    for with_realtime in (False, True):
        with check_units.unit_root(with_realtime=with_realtime) as root:
            scores[with_realtime], _ = check_units.exposure(ANALYZE, root, "rtrate.service")
    assert scores[True] > scores[False]


@needs_analyze
def test_check_units_tool_passes() -> None:
    result = subprocess.run(
        [sys.executable, str(CHECK_UNITS)], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "verify rtrate.service rtrate@.service rtrate@can0.service: clean" in result.stdout
    assert "rtrate.service + realtime.conf" in result.stdout
