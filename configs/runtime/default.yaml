# Control loop settings (runtime/config.py explains each default).
control_hz: 15.0
execute_steps: 8
lockstep_inference_steps: 2
max_frame_age_s: 0.25
abort_after_s: 2.0
watchdog_timeout_s: 0.2
start_tolerance_rad: 0.01
start_timeout_s: 15.0
settle_s: 0.3
