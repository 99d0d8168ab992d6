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
# The tool definition files of YOUR tools, from NDI (or the tool maker): copy them into configs/roms/ndi/.
# (configs/roms/*.rom describe the simulator's tools; a real camera would not recognise them.)
tools:
  - {id: Stylus, rom_file: roms/ndi/8700340.rom}     # NDI passive 4-marker probe
  - {id: Reference, rom_file: roms/ndi/8700449.rom}  # NDI passive reference
# After a pivot calibration (registration-service StartPivotCalibration / StopPivotCalibration prints the
# matrix), the tip can be published too: add
#   coordinate_definitions:
#     - {from: StylusTip, to: Stylus, matrix: [[1, 0, 0, tx], [0, 1, 0, ty], [0, 0, 1, tz], [0, 0, 0, 1]]}
# and StylusTipToReference to transform_names.
server:
  host: 127.0.0.1
  listening_port: 18944
  send_valid_transforms_only: true
  transform_names: [StylusToTracker, ReferenceToTracker, StylusToReference]
