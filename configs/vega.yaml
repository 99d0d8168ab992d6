# tracker-server on an NDI Polaris Vega over Ethernet (Combined API on TCP port 8765).
#
#   tracker-server --config configs/vega.yaml --device socket://P9-01234.local:8765
#
# No serial break and no COMM over TCP; the session starts with INIT.
device:
  url: "socket://192.168.1.10:8765"
  tracking_reply: BX
  rate_hz: 60
  reply_timeout_s: 1.0
tool_reference_frame: Tracker
tools:
  - {id: Stylus, rom_file: roms/stylus.rom}
  - {id: Reference, rom_file: roms/reference.rom}
coordinate_definitions:
  - from: StylusTip
    to: Stylus
    matrix: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -160], [0, 0, 0, 1]]
server:
  host: 127.0.0.1
  listening_port: 18944
  send_valid_transforms_only: true
  transform_names: [StylusToTracker, ReferenceToTracker, StylusToReference, StylusTipToReference]
