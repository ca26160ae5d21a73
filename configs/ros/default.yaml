# ROS 2 telemetry bridge (runtime/ros_bridge.py, docs/ros2.md). Every key is optional;
# the reasons for the defaults are in runtime/ros_env.py (RosBridgeConfig).
namespace: null          # /vlaconf/<robot>
node_name: vlaconf_bridge
camera: scene            # null: no image topic
image_hz: 5.0            # wall-clock rate cap [Hz]
image_max_width: 480     # downscale wider frames [px]; null: full size
diagnostics_hz: 5.0      # wall-clock rate cap [Hz]; supervisor state changes always publish
domain_id: null          # ROS_DOMAIN_ID, else 0
discovery: null          # ROS_AUTOMATIC_DISCOVERY_RANGE, else localhost
static_peers: []
queue_steps: 64
ros_log_files: false
