"""Configuration validation (YAML) and PLUS device-set XML import."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from tracker_server.config import ConfigError, load_config, with_overrides

GOOD = {
    "device": {
        "url": "serial:///dev/ttyUSB0?baud=115200",
        "tracking_reply": "BX",
        "rate_hz": 20,
        "reply_timeout_s": 1.0,
    },
    "tool_reference_frame": "Tracker",
    "tools": [
        {"id": "Stylus", "rom_file": "roms/stylus.rom"},
        {"id": "Reference", "rom_file": "roms/reference.rom"},
    ],
    "coordinate_definitions": [
        {
            "from": "StylusTip",
            "to": "Stylus",
            "matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -160], [0, 0, 0, 1]],
        }
    ],
    "server": {
        "host": "127.0.0.1",
        "listening_port": 18944,
        "send_valid_transforms_only": True,
        "transform_names": [
            "StylusToTracker",
            "ReferenceToTracker",
            "StylusToReference",
            "StylusTipToReference",
        ],
    },
}


def _write(rom_dir: Path, data: object) -> Path:
    path = rom_dir.parent / "tracker.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _mutated(path: list[object], value: object) -> dict:
    import copy

    data = copy.deepcopy(GOOD)
    node: object = data
    for key in path[:-1]:
        node = node[key]  # type: ignore[index]
    if value is KeyError:
        del node[path[-1]]  # type: ignore[index,arg-type]
    else:
        node[path[-1]] = value  # type: ignore[index]
    return data


def test_good_yaml_loads_with_typed_values(rom_dir: Path) -> None:
    config = load_config(_write(rom_dir, GOOD))
    assert config.device.url.path == "/dev/ttyUSB0"
    assert config.device.url.baud == 115200
    assert [t.id for t in config.tools] == ["Stylus", "Reference"]
    assert config.tools[0].rom_file == (rom_dir / "stylus.rom").resolve()
    assert len(config.tools[0].rom_bytes) == 752
    assert config.coordinate_definitions[0].name == "StylusTipToStylus"
    assert config.coordinate_definitions[0].matrix[2, 3] == -160
    assert config.server.transform_names[-1] == "StylusTipToReference"
    assert config.tool_transform_name("Stylus") == "StylusToTracker"


@pytest.mark.parametrize(
    ("path", "value", "fragment"),
    [
        (["device", "url"], "usb://x", "device.url"),
        (["device", "url"], "serial:///dev/ttyUSB0?baud=12345", "baud 12345"),
        (["device", "tracking_reply"], "GX", "device.tracking_reply"),
        (["device", "rate_hz"], -1, "device.rate_hz"),
        (["device", "rate_hz"], float("nan"), "device.rate_hz"),
        (["device", "colour"], "red", "unknown key"),
        (["tools"], [], "at least one tool"),
        (["tools", 0, "rom_file"], "roms/nope.rom", "tools[0].rom_file"),
        (["tools", 1, "id"], "Stylus", "duplicate tool id"),
        (["tools", 0, "id"], "StylusToX", "must not contain 'To'"),
        (["coordinate_definitions", 0, "matrix"], [[1, 0], [0, 1]], "coordinate_definitions[0].matrix"),
        (
            ["coordinate_definitions", 0, "matrix"],
            [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
            "rotation",
        ),
        (["server", "listening_port"], 70000, "server.listening_port"),
        (["server", "transform_names"], ["StylusTracker"], "<From>To<To>"),
        (["server", "transform_names"], ["StylusTipToReferenceFrame"], "longer than 20"),
        (["server", "send_valid_transforms_only"], "maybe", "server.send_valid_transforms_only"),
        (["device"], KeyError, "config.device: missing"),
        (["coordinate_definitions", 0, "error"], "big", "coordinate_definitions[0].error"),
    ],
)
def test_bad_yaml_names_the_key(rom_dir: Path, path: list[object], value: object, fragment: str) -> None:
    with pytest.raises(ConfigError, match=None) as info:
        load_config(_write(rom_dir, _mutated(path, value)))
    assert fragment in str(info.value)


def test_not_a_rom_file_is_refused(rom_dir: Path) -> None:
    (rom_dir / "stylus.rom").write_bytes(b"hello" * 100)
    with pytest.raises(ConfigError, match="not an NDI tool definition"):
        load_config(_write(rom_dir, GOOD))


def test_overrides_replace_device_host_and_port(rom_dir: Path) -> None:
    config = with_overrides(load_config(_write(rom_dir, GOOD)), "socket://10.1.2.3:8765", "0.0.0.0", 0)
    assert (config.device.url.scheme, config.device.url.host) == ("socket", "10.1.2.3")
    assert (config.server.host, config.server.listening_port) == ("0.0.0.0", 0)
    with pytest.raises(ConfigError, match="--device"):
        with_overrides(config, "ftp://x")


PLUS_XML = """<PlusConfiguration version="2.1">
  <DataCollection StartupDelaySec="1.0">
    <DeviceSet Name="PlusServer: NDI Polaris Vicra" Description="Stylus + Reference over serial" />
    <Device Id="TrackerDevice" Type="PolarisTracker" SerialPort="{port}" BaudRate="115200"
            AcquisitionRate="20" ToolReferenceFrame="Tracker">
      <DataSources>
        <DataSource Type="Tool" Id="Stylus"    RomFile="roms/stylus.rom" />
        <DataSource Type="Tool" Id="Reference" RomFile="roms/reference.rom" />
      </DataSources>
      <OutputChannels>
        <OutputChannel Id="TrackerStream"> <DataSource Id="Stylus" /> <DataSource Id="Reference" /> </OutputChannel>
      </OutputChannels>
    </Device>
  </DataCollection>
  <CoordinateDefinitions>
    <Transform From="StylusTip" To="Stylus" Matrix="1 0 0 0  0 1 0 0  0 0 1 -88.5  0 0 0 1"
               Error="0.55" Date="012617_105449" />
  </CoordinateDefinitions>
  <PlusOpenIGTLinkServer MaxNumberOfIgtlMessagesToSend="1" MaxTimeSpentWithProcessingMs="50"
      ListeningPort="18944" SendValidTransformsOnly="false" OutputChannelId="TrackerStream">
    <DefaultClientInfo>
      <MessageTypes> <Message Type="TRANSFORM" /> </MessageTypes>
      <TransformNames>
        <Transform Name="StylusTipToReference" /> <Transform Name="StylusToTracker" />
        <Transform Name="ReferenceToTracker" />
      </TransformNames>
    </DefaultClientInfo>
  </PlusOpenIGTLinkServer>
</PlusConfiguration>
"""


def test_plus_device_set_xml_import(rom_dir: Path) -> None:
    path = rom_dir.parent / "plus.xml"
    path.write_text(PLUS_XML.format(port="/dev/ttyUSB0"))
    config = load_config(path)
    assert config.device.url.path == "/dev/ttyUSB0"
    assert config.device.url.baud == 115200
    assert config.device.rate_hz == 20
    assert config.tool_reference_frame == "Tracker"
    assert [t.id for t in config.tools] == ["Stylus", "Reference"]
    assert config.server.transform_names == ("StylusTipToReference", "StylusToTracker", "ReferenceToTracker")
    assert config.server.listening_port == 18944
    assert config.server.send_valid_transforms_only is False
    (definition,) = config.coordinate_definitions
    assert definition.name == "StylusTipToStylus"
    np.testing.assert_array_equal(definition.matrix[:3, 3], [0, 0, -88.5])
    assert definition.error == pytest.approx(0.55)


def test_plus_xml_numbered_port_and_vega(rom_dir: Path) -> None:
    path = rom_dir.parent / "plus.xml"
    path.write_text(PLUS_XML.format(port="1"))
    assert load_config(path).device.url.path == "/dev/ttyUSB0"
    path.write_text(
        PLUS_XML.format(port="1").replace('SerialPort="1"', 'NetworkHostname="10.0.0.9" NetworkPort="8765"')
    )
    url = load_config(path).device.url
    assert (url.scheme, url.host, url.port) == ("socket", "10.0.0.9", 8765)


@pytest.mark.parametrize(
    ("edit", "fragment"),
    [
        (lambda s: s.replace('Type="PolarisTracker"', 'Type="OpticalMarkerTracker"'), "no device with Type"),
        (lambda s: s.replace('ListeningPort="18944" ', ""), "ListeningPort"),
        (lambda s: s.replace("roms/stylus.rom", "roms/missing.rom"), "RomFile"),
        (lambda s: s.replace("0 0 1 -88.5  0 0 0 1", "0 0 1"), "Matrix"),
        (lambda s: s.replace("<PlusOpenIGTLinkServer", "<PlusOpenIGTLinkServer<"), "not well-formed"),
        (lambda s: s.replace('AcquisitionRate="20"', 'AcquisitionRate="fast"'), "Device@AcquisitionRate"),
        (lambda s: s.replace('Error="0.55"', 'Error="-1"'), "@Error"),
        (lambda s: s.replace('SerialPort="/dev/ttyUSB0"', 'SerialPort="COM3"'), "SerialPort"),
    ],
)
def test_bad_plus_xml_names_the_element(rom_dir: Path, edit, fragment: str) -> None:
    path = rom_dir.parent / "plus.xml"
    path.write_text(edit(PLUS_XML.format(port="/dev/ttyUSB0")))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert fragment in str(info.value)


def test_xml_entity_expansion_is_refused(rom_dir: Path) -> None:
    path = rom_dir.parent / "bomb.xml"
    path.write_text(
        '<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "aaaa">]><PlusConfiguration>&a;</PlusConfiguration>'
    )
    with pytest.raises(ConfigError):
        load_config(path)


def test_shipped_configs_load(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2] / "configs"
    if not (root / "roms" / "stylus.rom").exists():
        pytest.fail("configs/roms/*.rom are missing (shipped by the simulator)")
    for name in ("sim.yaml", "plus-vicra.xml"):
        config = load_config(root / name)
        assert config.tools, name
        assert "StylusToTracker" in config.server.transform_names, name
    # The hardware configs name the user's own NDI tool files, which are not shipped: they refuse to start,
    # naming the file, until those are in place — then they load.
    for name in ("vicra.yaml", "vega.yaml"):
        with pytest.raises(ConfigError, match=r"roms/ndi/8700340\.rom.*not found"):
            load_config(root / name)
        copy = tmp_path / name
        copy.write_text((root / name).read_text())
        (tmp_path / "roms" / "ndi").mkdir(parents=True, exist_ok=True)
        for rom in ("8700340.rom", "8700449.rom"):
            (tmp_path / "roms" / "ndi" / rom).write_bytes((root / "roms" / "stylus.rom").read_bytes())
        config = load_config(copy)
        assert [tool.id for tool in config.tools] == ["Stylus", "Reference"], name
        assert config.coordinate_definitions == (), name  # no simulator tip on a real cart
        assert "StylusToReference" in config.server.transform_names, name


def test_cli_exits_2_on_bad_config(rom_dir: Path) -> None:
    path = _write(rom_dir, _mutated(["device", "rate_hz"], "fast"))
    result = subprocess.run(
        [sys.executable, "-m", "tracker_server.cli", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert result.returncode == 2
    assert "device.rate_hz" in result.stderr


def test_binary_or_list_yaml_is_refused(tmp_path: Path) -> None:
    binary = tmp_path / "x.yaml"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(binary)
    listed = tmp_path / "y.yaml"
    listed.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_config(listed)
