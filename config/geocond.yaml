# GeoCond-ROS parameters of every node, ROS 2 params-file format (config/demo.yaml is this file with
# the predictor's refinement set to "always", so the demo can report BA-always accuracy):
#   python -m geocond_ros.nodes.<node> --ros-args --params-file config/geocond.yaml
#   geocond launch --config config/geocond.yaml      ros2 launch geocond_ros geocond.launch.py
# One section per node name (its ros__parameters); `/**` applies to every node. Values equal the
# declared defaults unless a comment says why not; descriptions: `ros2 param describe` or the
# PARAMETERS table of geocond_ros/nodes/<node>.py. Floats keep a decimal point (the nodes also take an
# integer for a double, README "Parameter values"); empty lists are left out (rcl's parser reads `[]` as unset).
# Set by the launcher, not here: bag_player.bag / rate / wait_*, recorder.output / topics,
# pose_graph.journal (geocond_ros/supervisor.py, build_graph).

/**:
  ros__parameters:
    diagnostics_period: 1.0  # Seconds between /diagnostics reports.

batcher:
  ros__parameters:
    image_topic: "/camera/image_raw"  # Input sensor_msgs/Image topic.
    # Input sensor_msgs/CameraInfo topic ('' = none: batches carry no camera_info).
    camera_info_topic: "/camera/camera_info"
    batch_topic: "/geocond/image_batch"  # Output msg_defs/ImageBatch topic.
    batch_size: 5  # Frames per batch S (>= 2).
    stride: 2  # Keyframes between the first frames of consecutive batches (>= 1; < batch_size overlaps).
    keyframe_policy: "all"  # Which valid frames become keyframes: all, every_k or motion.
    keyframe_every: 1  # every_k: keep every k-th valid frame (the first one included).
    # motion: minimum mean absolute grey-level difference (0..255) between the thumbnails of a frame and
    # of the last keyframe.
    min_motion: 4.0
    motion_thumbnail: 64  # motion: width in pixels of the grey thumbnails compared.
    # '' = sliding window with stride; else a bounded buffer of batch_size frames with this
    # geocond_core.experiments.streaming eviction policy (uncertainty, native, fusion, overlap, uniform, reservoir,
    # fifo).
    eviction_policy: ""
    eviction_options: "{}"  # JSON object of keyword arguments of the eviction policy (e.g. {"k": 3}).
    # Input msg_defs/EdgeReliabilityArray topic: edge scores for eviction policies.
    edges_topic: "/geocond/edges"
    # CameraInfo for an image: stamp (exact stamp), latest, or stamp_or_latest (exact when already
    # received, else latest).
    camera_info_match: "stamp_or_latest"
    camera_info_timeout: 0.5  # Seconds an image waits for its CameraInfo before it is dropped.
    first_frame_id: 0  # Frame id of the first keyframe (ids count up from it).
    first_batch_id: 0  # Batch id of the first batch (ids count up from it).
    frame_id: ""  # header.frame_id of the batches ('' = the images' frame_id).
    # Subscribe to the camera with reliable QoS (default best effort: matches any camera driver).
    input_reliable: false
    input_depth: 10  # KEEP_LAST depth of the camera subscriptions.
    qos_depth: 10  # KEEP_LAST depth of the reliable ImageBatch publisher.
    # Consecutive images of one new size that restart the stream at that size (0 = never: other sizes are
    # always rejected).
    size_reset_count: 10
    stale_after: 5.0  # Seconds without input before /diagnostics warns (0 = never).

frontend:
  ros__parameters:
    backbone: "classical"  # Backbone adapter name (geocond_core.backbones registry), e.g. classical, vggt.
    # Local checkpoint file (or folder) of a learned backbone; validated at start-up, never a URL.
    weights: ""
    device: "cpu"  # Torch device of learned backbones (ignored by classical).
    backbone_options: "{}"  # JSON object of extra keyword arguments for the backbone constructor.
    needs_intrinsics: "auto"  # Reject batches without camera_info: auto (classical: yes), true or false.
    input_topic: "/geocond/image_batch"  # Input msg_defs/ImageBatch topic.
    output_topic: "/geocond/backbone_output"  # Output msg_defs/BackboneOutput topic.
    world_frame: ""  # header.frame_id of the outputs ('' = '<batch frame_id>_world').
    backbone_version: ""  # backbone_version written into the outputs.
    qos_depth: 10  # KEEP_LAST depth of the reliable input and output.
    queue_size: 4  # Batches waiting for the backbone; when full the oldest is dropped (counted).

predictor:
  ros__parameters:
    # model: default = the shipped geocond_core/models/geocond_real.pt (machine path)
    image_batch_topic: "/geocond/image_batch"  # Input msg_defs/ImageBatch topic.
    backbone_output_topic: "/geocond/backbone_output"  # Input msg_defs/BackboneOutput topic.
    edges_topic: "/geocond/edges"  # Output msg_defs/EdgeReliabilityArray topic.
    markers_topic: "/geocond/edge_markers"  # Output visualization_msgs/MarkerArray topic.
    capture_topic: "/geocond/capture_request"  # Output msg_defs/CaptureRequest topic.
    qos_depth: 10  # KEEP_LAST depth of inputs and outputs (reliable).
    cache_size: 16  # Batches kept while waiting for their other half (oldest dropped first).
    queue_size: 32  # Matched batches waiting for processing (oldest dropped first when full).
    match_timeout: 10.0  # Seconds a half-matched batch waits before it is dropped.
    refinement: "gated"  # Bundle adjustment: off, gated (when an edge is REFINE) or always.
    half_samples: 32  # Halves of a refined tuple's tracks that bundle adjustment re-solves for the half-sample variances of its edges (when the covariance model publishes them; control.half_samples.HALF_SAMPLES): fewer are faster and noisier, about 8 ms each.
    gate_threshold: -1.0  # REFINE when the gate g >= this; negative: the checkpoint's threshold (chosen on its validation split).
    prune_probability: 0.5  # PRUNE when the calibrated failure probability >= this.
    prune_uncertainty: .inf  # PRUNE when u >= this (used only without calibration).
    min_parallax_deg: 1.0  # A pruned edge below this parallax becomes REQUEST_VIEWS.
    min_covisibility: 0.2  # A pruned edge below this co-visibility becomes REQUEST_VIEWS.
    gamma: 1.0  # Fusion weight w = exp(-gamma u).
    min_trusted_edges: 3  # Fewer trusted (KEEP/REFINE) edges in a batch -> CaptureRequest.
    # CaptureRequest when the batch's mean calibrated failure probability exceeds this (adaptive capture).
    capture_threshold: 0.5
    feature_stride: 8  # Pixel stride of the conditioning features.
    # Keep freed heap memory for the next batch instead of returning it to the kernel (glibc).
    retain_freed_memory: true

pose_graph:
  ros__parameters:
    edges_topic: "/geocond/edges"  # Input msg_defs/EdgeReliabilityArray topic.
    estimate_topic: "/geocond/pose_graph"  # Output msg_defs/PoseGraphEstimate topic.
    poses_topic: "/geocond/poses"  # Output geometry_msgs/PoseArray topic (for viewers).
    solver: "chordal_lm"  # Rotation averaging solver: chordal_lm, shonan or gnc_tls.
    window: 0  # Keep the newest N frames (0 = keep every frame).
    use_weights: true  # Weight edges by exp(-gamma u) from the edge array (False = uniform).
    use_refined: true  # Use the refined rotation of REFINE edges that were refined.
    # Keep PRUNE / REQUEST_VIEWS edges as join candidates; each solve adds the lowest-u ones that join the kept
    # edges' components (frames only pruned edges reach get a rotation; the others do not move).
    join_components: false
    frame_id: "world"  # frame_id of the published estimate.
    qos_depth: 10  # KEEP_LAST depth of the publishers (reliable, transient local: a transient-local subscriber that joins late gets the newest qos_depth estimates; 1 = the latest only).
    # KEEP_LAST depth of the edge-array subscription (reliable; arrays are small, a deep reader queue absorbs
    # bursts while a solve holds the interpreter).
    input_depth: 100

assessor:
  ros__parameters:
    service_name: "/geocond/assess_edges"  # Name of the msg_defs/srv/AssessEdges service (also remappable).
    # The frontend's backbone (same meaning as in its section):
    backbone: "classical"
    weights: ""
    device: "cpu"
    backbone_options: "{}"
    needs_intrinsics: "auto"  # Refuse requests without camera_info: auto (classical: yes), true or false.
    world_frame: ""  # header.frame_id of the edges ('' = '<request header.frame_id>_world').
    backbone_version: ""
    # The predictor's head, covariance and decision policy (same meaning as in its section):
    # model: default = the shipped geocond_core/models/geocond_real.pt (machine path)
    covariance_model: ""
    refinement: "gated"  # Without images in the request nothing can be refined (the reply says so).
    half_samples: 32
    gate_threshold: -1.0
    prune_probability: 0.5
    prune_uncertainty: .inf
    min_parallax_deg: 1.0
    min_covisibility: 0.2
    gamma: 1.0
    min_trusted_edges: 3
    capture_threshold: 0.5
    feature_stride: 8
    retain_freed_memory: true

bag_player:
  ros__parameters:
    # bag: given by `geocond launch --bag B` / the bag:=B launch argument
    rate: 1.0  # Playback speed factor: 1.0 = real time, 2.0 = twice as fast, 0 = as fast as possible.
    loop: false  # Replay the bag repeatedly.
    loop_count: 0  # With loop: number of passes (0 = until interrupted).
    start_offset: 0.0  # Seconds of the bag to skip, counted from its first message.
    # Before playing, wait until every topic (or every wait_topics entry) has at least this many
    # subscribers.
    wait_for_subscribers: 0
    wait_timeout: 30.0  # Seconds to wait for subscribers before giving up (exit status 2).
    settle_time: 0.3  # Seconds to wait after subscribers matched (lets both sides finish discovery).
    ack_timeout: 30.0  # Seconds to wait for acknowledgements (flow control and before exiting).
    qos_depth: 100  # KEEP_LAST depth of the reliable publishers.

recorder:
  ros__parameters:
    # output: given by `geocond launch --record OUT` / the record:=OUT launch argument
    all_topics: false  # Record every topic that appears in the graph (except 'exclude').
    exclude: ["/rosout", "/parameter_events"]  # Topics never recorded by all_topics.
    qos_depth: 100  # KEEP_LAST depth of the subscriptions.
    discovery_period: 0.2  # Seconds between looks at the ROS graph for new publishers.
    flush_period: 1.0  # Seconds between flushes of the pending chunk to disk (0 = only at close).
    drain_timeout: 3.0  # Seconds at most to take queued messages after a stop signal.
    compress: false  # zstd-compress the MCAP chunks.
