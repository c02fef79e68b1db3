"""firmware_proto/james_mc.dbc: generated from the tables, loadable by cantools, decodes every golden vector."""

from __future__ import annotations

import importlib.util
import tomllib
from pathlib import Path

import can
import cantools
import pytest

from jamesd.can.boards import commands_sent
from jamesd.can.tables import load_tables

PROTO = Path(__file__).resolve().parents[1] / "firmware_proto"
DBC = PROTO / "james_mc.dbc"
GOOD = sorted(p for p in (PROTO / "vectors").glob("*.log") if not p.name.startswith("malformed"))


def _make_dbc():
    spec = importlib.util.spec_from_file_location("make_dbc", PROTO / "make_dbc.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC))


def test_committed_dbc_is_the_generators_output() -> None:
    generated = _make_dbc().dbc_text().replace("\r\n", "\n")
    assert DBC.read_text() == generated, f"regenerate: python firmware_proto/make_dbc.py > {DBC}"


def test_every_command_jamesd_sends_is_a_multiplexed_entry(db) -> None:
    t = load_tables()
    msg = db.get_message_by_name("CMD_11")
    mux = msg.get_signal_by_name("code")
    names = {str(v) for v in mux.choices.values()} if mux.choices else set()
    for gen in ("g1", "g2"):
        sent = commands_sent(gen) | {"GET_FIRMWARE_VERSION"}
        assert names >= sent
        for name in sent:
            assert int(mux.choice_to_number(name)) == t.generation("g2" if name == "GET_FIRMWARE_VERSION"
                                                                   else gen).command(name).code


@pytest.mark.parametrize("log", GOOD, ids=lambda p: p.name)
def test_cantools_decodes_every_vector_frame_to_its_meaning(db, log: Path) -> None:
    meanings = tomllib.loads(log.with_suffix(".expect.toml").read_text())["frame"]
    frames = list(can.CanutilsLogReader(str(log)))
    for frame, want in zip(frames, meanings, strict=True):
        got = db.decode_message(frame.arbitration_id, bytes(frame.data), decode_choices=False, allow_truncated=True)
        values = {k: v for k, v in want.get("values", {}).items() if not k.startswith("reserved")}
        kind = want["kind"]
        where = f"{log.name} line {want['line']}"
        if kind in ("command", "reply"):
            assert got["axis"] == want["channel"], where
            t = load_tables()
            spec = t.generation("g1").commands.get(want["name"]) or t.generation("g2").command(want["name"])
            assert got["code"] == spec.code, where
            for field, v in values.items():
                assert got[f"{want['name']}_{field}"] == v, f"{where}: {field}"
        elif kind == "broadcast":
            for field, v in values.items():
                assert got[field] == v, f"{where}: {field}"
        elif kind == "bootloader_request":
            assert got["command"] == want["code"], where
        elif kind == "discovery_reply":
            assert got["command"] == 0xFF and got["version_hi"] == want["version"] >> 8, where
            assert got["version_lo"] == want["version"] & 0xFF and got["board_type"] == want["board_type"], where
            if want["length"] == 5:
                assert got["build"] == want["build"], where
        elif kind == "bootloader_reply":
            assert got["command"] == want["code"], where
