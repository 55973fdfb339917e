# The built-in defaults, every key written out (eval/run/config.py; tests check this file equals them).
# Compose another config from it with `defaults: [default.yaml]`; override any key on the command
# line as section.key=value, e.g. `run.batch_size=16 protocol.name=mvpnav_release`.

protocol:
  name: habitat              # preset of eval.world.protocol.PRESETS: habitat, mvpnav_release
  # null keeps the preset's value; a number replaces it (metres, degrees, steps).
  success_distance: null     # habitat 0.1 m to a view point; mvpnav_release 1.0 m
  view_point_radius: null    # view points within this distance of the object (1.0 m)
  forward_step: null         # one MOVE_FORWARD (0.25 m)
  turn_angle_deg: null       # one turn (habitat 30 degrees; mvpnav_release 10 degrees)
  max_steps: null            # step limit (500)
  agent_radius: null         # 0.18 m
  camera_height: null        # 0.88 m
  min_geodesic: null         # episode start distance bounds (1.0 m ..
  max_geodesic: null         #   .. 30.0 m)

planner:                     # mvpnav_jax.PlannerParams; turn angle and step come from the protocol
  sigma_theta_deg: 30.0      # directional layer spread, DEGREES (PlannerParams holds radians)
  k_obstacle: 1.0            # traversability penalty per metre to an obstacle (paper)
  k_unknown: 0.5             # traversability penalty per metre to an unknown cell (paper)
  eta_explored: 0.5          # semantic weight of an already explored entity (paper)
  sigma_extent: 1.0          # entity sigma = sigma_extent * half its footprint diagonal
  sigma_min: 0.25            # lower bound on an entity's sigma, metres
  explore_weight: 0.5        # peak exploration reward at frontiers (explore mode)
  explore_sigma: 1.0         # width of the exploration reward, metres
  replan_radius: 3.0         # epsilon: next stage's reasoning starts this close to g_mid (paper)
  window_radius: 1.5         # half side of the local solve's sliding window, metres
  stop_radius: 0.25          # STOP this close to g_mid, metres
  stg_lookahead: 0.5         # short-term goal within this distance of the agent, metres
  min_speed: 0.1             # lower bound of the local solve's front speed near obstacles
  min_goal_distance: 1.0     # g_mid at least this far from the agent, metres

perception:
  geometry: simulated        # simulated, oracle, vggt, depth_anything_3
  segmentation: simulated    # simulated, oracle, grounded_sam
  oracle: false              # true: both backends are "oracle" (perfect perception)
  occupancy_stride: 2        # pixel stride of the back-projection into BEV occupancy
  min_baseline: 0.3          # metres; below it scale comes from the camera height, not Umeyama
  iou_threshold: 0.15        # 3D IoU to associate a detection with a GSSL entry
  gssl_capacity: 128         # entity slots of the GSSL
  map_range: 5.0             # metres of depth beyond which pixels stay out of the map
  free_space: true           # rays crossing a cell at the agent's heights count against its obstacles
  simulated:                 # the simulated foundation models' rates (SimulatedPerceptionConfig)
    model_frame: random      # random, first_camera or world
    scale_range: [0.5, 2.0]  # model units per metre, drawn log-uniformly per stage
    translation_std: 2.0     # model units, the random frame's origin offset per axis
    noise_base: 0.01         # depth sigma = noise_base + noise_quadratic * z^2, metres
    noise_quadratic: 0.01
    edge_threshold: 0.05     # relative bend of inverse depth that marks a discontinuity
    flying_pixel_rate: 0.3   # fraction of discontinuity pixels given an in-between depth
    drop_rate: 0.01          # fraction of valid depth pixels dropped
    max_range: 8.0           # metres; depth beyond becomes 0
    miss_rate: 0.1           # detection miss probability: base term ..
    small_miss_rate: 0.4     #   .. small-instance term ..
    small_area: 100.0        #   .. (its scale, pixels) ..
    far_miss_rate: 0.2       #   .. far term ..
    far_distance: 8.0        #   .. (its full distance, metres)
    confusion_rate: 0.1      # probability of a similar category's label
    erode_px: 1              # pixels eroded from every mask's border
    min_area: 20             # pixels a mask needs after erosion
    score_range: [0.4, 0.95] # uniform detection scores

reasoning:
  backend: cooccurrence      # cooccurrence, embedding, uniform, chat
  judge_accuracy: 0.9        # offline backends: probability the judge step is right
  chat:                      # the chat backend: an OpenAI-compatible endpoint
    base_url: https://api.openai.com/v1
    model: gpt-4o-mini
    api_key_env: OPENAI_API_KEY   # NAME of the environment variable with the key, never the key
    timeout: 30.0            # seconds per request
    retries: 2               # attempts after a request's first failure
    cache_path: null         # reply cache file; null for none
    judge_with_images: false
    max_tokens: null         # per reply; null: sized to the reply's schema
    concurrency: 8           # requests in flight together
    response_format: json_schema   # then json_object+schema, json_object where refused

agent:
  scan_turns: 0              # initial scan; 0: one full turn at the protocol's turn angle
  stage_max_frames: 30       # frames per stage (the paper: over ~50 risks out-of-memory)
  stage_max_steps: 30        # a new stage after this many steps (paper)
  min_stage_steps: 5         # steps before nearing g_mid may end a stage
  judge_radius: 0.7          # metres from the target's seen surface at which judge mode starts
  judge_max_turns: 6         # turns judge mode may take to face the target
  judge_stop_gap: 0.4        # then steps toward it while farther than this from its surface
  judge_max_steps: 4         # (at most this many steps, while its own map is free ahead)
  judge_frames: 8            # the judge looks at the agent's latest frames (approach and turns)
  keep_goal_stages: 2        # an explore stage out of steps before g_mid keeps it (stages in a row)
  keep_goal_unknown: 1.0     # while g_mid is free with unknown cells this close (m)
  blocked_steps: 2           # steps in a row the local plan is blocked (unreachable, not floor): a new stage
  stuck_steps: 12            # no stuck_distance of progress in this many steps: recovery
  stuck_distance: 0.3
  recovery_steps: 6
  planner_entities: 32       # entity slots passed to the planner
  collision_radius: 0.1      # obstacle disc a collision marks in the agent's own map
  semantic_reprojection: true   # the ablated modules (configs/ablations.yaml)
  exploration_memory: true
  llm_rating: true
  value_map_snapshots: 4     # kept for the report; 0: none
  trajectory_samples: 12     # kept for the report; 0: none

run:
  scenes: procedural         # procedural[:N], ProcTHOR houses (.json, .jsonl[.gz], a folder), scenes, meshes
  asset_db: null             # ProcTHOR asset-database.json
  num_scenes: 10
  episodes: 100
  episodes_file: null        # a Habitat ObjectNav json.gz (or folder) to run instead of sampling
  seed: 0
  batch_size: 8              # episodes simulated at once
  out: runs/default
  checkpoint_every: 10       # finished episodes between checkpoints
  prefetch: true             # convert and sample the next house on a background thread
  videos: 0                  # after the run, replay this many episodes (failures first) as videos
  ray: null                  # run on Ray: local:N, auto or a cluster's address (--ray)
  ray_cpus_per_worker: null  # CPUs per Ray worker (null: the cores shared out; 1 on a cluster)
  ray_ship_data: false       # send the scene files to every Ray worker (else only where missing)
  record_decisions: false    # keep every stage decision in DIR/decisions/ (mvpnav tune reads them)
