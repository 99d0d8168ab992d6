# tracker-server on a real NDI Polaris Vicra on the first USB serial adapter.
#
#   tracker-server list-ports                       # find the adapter (USB vid:pid, serial number)
#   tracker-server --config configs/vicra.yaml [--device serial:///dev/ttyUSB1?baud=115200]
#
# The link starts at 9600 8N1 (after a serial break if needed); COMM then switches to `baud`.
# Some Vicra firmware answers BX badly with three or more tools; use tracking_reply: TX there.
device:
  url: "serial:///dev/ttyUSB0?baud=115200"
  tracking_reply: BX
  rate_hz: 20
  reply_timeout_s: 1.0
tool_reference_frame: Tracker
tools:
  - {id: Stylus, rom_file: roms/stylus.rom}
  - {id: Reference, rom_file: roms/reference.rom}
coordinate_definitions:
  # Replace with your stylus's pivot calibration (registration-service StartPivotCalibration).
  - from: StylusTip
    to: Stylus
    matrix: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -160], [0, 0, 0, 1]]
server:
  host: 127.0.0.1
  listening_port: 18944
  send_valid_transforms_only: true
  transform_names: [StylusToTracker, ReferenceToTracker, StylusToReference, StylusTipToReference]
