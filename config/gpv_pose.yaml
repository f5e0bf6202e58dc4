# Parameters of the gpv_pose node (gpv_pose_ros/node/pose_node.py). Every value here is the default.
# Use: gpv-pose-node --ros-args --params-file config/gpv_pose.yaml
#      (or ros2 launch gpv_pose gpv_pose.launch.py params_file:=...)
# "/**" applies the block to the node whatever its name or namespace.
/**:
  ros__parameters:
    # A packaged model by name: "default" (1028 points) or "fast" (256 points, for CPUs that
    # cannot hold the frame rate at 1028), or a model file: .safetensors written by
    # `gpv-pose train`, or the authors' GPV-Pose .pth. "" = "default"
    # (gpv_pose_core/model/weights/gpv_pose_default.safetensors).
    checkpoint: ""
    device: "cpu"              # torch device, e.g. "cpu" or "cuda:0"
    precision: "auto"          # auto | fp32 | bf16 | int8 (auto: bf16 on CPUs with AMX / capable GPUs)
    num_points: 0              # points per object mask; 0 = as the checkpoint was trained
    min_valid_points: 50       # masks with fewer valid depth pixels are skipped with a warning
    max_objects: 0             # most objects per frame (largest masks first); 0 = no limit
    samples: 1                 # point draws per object, poses averaged (1..16; x the network's work)
    refine_box: true           # refine box centre / size from the object's points (rotation kept)
    refine_handle: true        # turn mugs toward the handle their points show, centre on the body
    refine_faces: true         # snap cameras' rotations to the flat faces their points show
    refine_laptop: true        # turn laptops' rotations onto their base and lid planes
    refine_axis: true          # turn bottles' and cans' up axes onto their axis of revolution
    refine_heading: true       # turn cameras about their up axis where the heading check is sure
    refine_up: true            # tilt cameras, bowls, mugs onto the up axis the up check reads
    handle_network: true       # the mug handle step reads the mug heading network as its prior
    # Remap the segmenter's category ids to NOCS ids (1 bottle, 2 bowl, 3 camera, 4 can,
    # 5 laptop, 6 mug) as "from:to" strings; "to" = 0 ignores that category. Example:
    # category_id_map: ["7:1", "9:6", "3:0"]
    label_8bit_mode: "category"  # 8-bit labels: "category" (value = category id) | "panoptic"
    sync_slop_s: 0.02          # largest depth/label stamp difference of one frame (seconds)
    sync_queue_size: 30        # messages per input waiting for a partner (1 s of 30 Hz depth)
    qos_depth: 5               # input subscription history depth
    qos_reliability: "best_effort"  # best_effort (sensor data) | reliable
    camera_info_latched: false # true: camera info reliable + transient local (a latched publisher)
    publish_overlay: false     # always publish ~/overlay (else only while subscribed)
    publish_tf: true           # one TF frame per object on /tf: camera frame -> <tf_prefix><category>_<n>
    tf_prefix: ""              # prefix of the objects' TF frame names, e.g. "robot1/"
    warning_throttle_s: 5.0    # each kind of warning is logged at most once per period
    diagnostics_period_s: 1.0  # /diagnostics period (seconds)
    seed: -1                   # point-sampling seed for reproducible output; -1 = unseeded
    workers: 1                 # frames estimated at once (more: a little more throughput, more latency)
    threads_per_worker: 0      # torch threads per worker; 0 = torch's thread count / workers
