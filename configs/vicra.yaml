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
