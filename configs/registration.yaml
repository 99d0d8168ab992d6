# registration-service with the simulator (see docs/registration-service.md); on a cart with a real
# tracker use configs/registration-cart.yaml, which carries no simulator tip.
# Relative paths are resolved against this file's folder.

tracker:            # the tracker-server to subscribe to (--tracker HOST:PORT overrides)
  host: 127.0.0.1
  port: 18944

server:             # where Slicer and regctl connect (--host/--port override)
  host: 127.0.0.1
  port: 18945

tools:              # transform names published by tracker-server
  pointer: StylusToReference       # stylus marker in the patient-reference frame
  reference: ReferenceToTracker    # used only to report whether the reference is visible
  pointer_to_tracker: StylusToTracker

# StylusTipToStylus. This is vicra-sim's stylus, so the simulator needs no pivot calibration.
# For a real stylus, set its tip offset here or run StartPivotCalibration / StopPivotCalibration.
tip_calibration:
  translation_mm: [0.0, 0.0, -160.0]

# model: path/to/bone.stl       # default: the bundled proximal femur
# planned_landmarks: plan.mrk.json

collection:
  min_frames: 10               # valid frames needed for one averaged point
  window_s: 1.0                # ... within this many seconds
  max_spread_mm: 1.0           # RMS distance of the frames from their mean; above = moving.
                               # Vicra noise at a 160 mm stylus tip gives about 0.4-0.5 mm.
  timeout_s: 3.0               # how long a Collect* command waits for a still window
  pose_max_age_s: 0.5          # a pose older than this counts as lost
  surface_min_distance_mm: 10  # default spacing for StartSurfaceSampling

registration:
  fle_mm: 1.5                  # landmark localisation error (RMS 3D, mm): FRE gate and expected TRE
  tracker_noise_mm: 0.25       # Vicra RMS noise (mm): surface-point weighting and expected TRE
  max_iterations: 100          # surface registration iterations (RegisterSurface MaxIterations overrides)
  landmarks_on_surface: true   # landmarks are touched on the bone; false for divots, bone screws or skin markers

session_dir: ../sessions
