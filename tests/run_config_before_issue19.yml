!!python/object:atlasgs_ns.engine.trainer.AtlasGSTrainerConfig
_target: !!python/name:atlasgs_ns.engine.trainer.AtlasGSTrainer ''
data: null
experiment_name: null
gradient_accumulation_steps: {}
load_checkpoint: null
load_config: null
load_dir: null
load_scheduler: true
load_step: null
log_gradients: false
logging: !!python/object:nerfstudio.configs.base_config.LoggingConfig
  local_writer: !!python/object:nerfstudio.configs.base_config.LocalWriterConfig
    _target: !!python/name:nerfstudio.utils.writer.LocalWriter ''
    enable: true
    max_log_size: 10
    stats_to_track: !!python/tuple
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Train Iter (time)
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Train Rays / Sec
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Test PSNR
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Vis Rays / Sec
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Test Rays / Sec
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - ETA (time)
  max_buffer_size: 20
  profiler: basic
  relative_log_dir: !!python/object/apply:pathlib.PosixPath []
  steps_per_log: 10
machine: !!python/object:nerfstudio.configs.base_config.MachineConfig
  device_type: cuda
  dist_url: auto
  machine_rank: 0
  num_devices: 1
  num_machines: 1
  seed: 42
max_num_iterations: 40000
method_name: atlasgs
mixed_precision: false
optimizers:
  color_mlp:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: &id001 !!python/name:torch.optim.adam.Adam ''
      eps: 1.0e-15
      fused: true
      lr: 0.008
      max_norm: null
      weight_decay: 0
    scheduler: !!python/object:nerfstudio.engine.schedulers.ExponentialDecaySchedulerConfig
      _target: &id002 !!python/name:nerfstudio.engine.schedulers.ExponentialDecayScheduler ''
      lr_final: 5.0e-05
      lr_pre_warmup: 1.0e-08
      max_steps: 40000
      ramp: cosine
      warmup_steps: 0
  covariance_mlp:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: *id001
      eps: 1.0e-15
      fused: true
      lr: 0.004
      max_norm: null
      weight_decay: 0
    scheduler: !!python/object:nerfstudio.engine.schedulers.ExponentialDecaySchedulerConfig
      _target: *id002
      lr_final: 0.004
      lr_pre_warmup: 1.0e-08
      max_steps: 40000
      ramp: cosine
      warmup_steps: 0
  geometry_features:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: *id001
      eps: 1.0e-15
      fused: true
      lr: 0.0075
      max_norm: null
      weight_decay: 0
    scheduler: null
  offsets:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: *id001
      eps: 1.0e-15
      fused: true
      lr: 0.01
      max_norm: null
      weight_decay: 0
    scheduler: !!python/object:nerfstudio.engine.schedulers.ExponentialDecaySchedulerConfig
      _target: *id002
      lr_final: 0.0001
      lr_pre_warmup: 1.0e-08
      max_steps: 40000
      ramp: cosine
      warmup_steps: 0
  opacity_mlp:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: *id001
      eps: 1.0e-15
      fused: true
      lr: 0.002
      max_norm: null
      weight_decay: 0
    scheduler: !!python/object:nerfstudio.engine.schedulers.ExponentialDecaySchedulerConfig
      _target: *id002
      lr_final: 2.0e-05
      lr_pre_warmup: 1.0e-08
      max_steps: 40000
      ramp: cosine
      warmup_steps: 0
  plane_indicators:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: *id001
      eps: 1.0e-15
      fused: true
      lr: 0.0001
      max_norm: null
      weight_decay: 0
    scheduler: null
  scaling:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: *id001
      eps: 1.0e-15
      fused: true
      lr: 0.007
      max_norm: null
      weight_decay: 0
    scheduler: null
  semantic_features:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: *id001
      eps: 1.0e-15
      fused: true
      lr: 0.0075
      max_norm: null
      weight_decay: 0
    scheduler: null
  semantic_mlp:
    optimizer: !!python/object:atlasgs_ns.engine.optimizers.FusedAdamOptimizerConfig
      _target: *id001
      eps: 1.0e-15
      fused: true
      lr: 0.004
      max_norm: null
      weight_decay: 0
    scheduler: !!python/object:nerfstudio.engine.schedulers.ExponentialDecaySchedulerConfig
      _target: *id002
      lr_final: 0.0001
      lr_pre_warmup: 1.0e-08
      max_steps: 40000
      ramp: cosine
      warmup_steps: 0
output_dir: !!python/object/apply:pathlib.PosixPath
- outputs
pipeline: !!python/object:atlasgs_ns.engine.trainer.AtlasGSPipelineConfig
  _target: !!python/name:atlasgs_ns.engine.trainer.AtlasGSPipeline ''
  datamanager: !!python/object:atlasgs_ns.data.datamanager.AtlasGSDatamanagerConfig
    _target: !!python/name:atlasgs_ns.data.datamanager.AtlasGSDatamanager ''
    cache_images: gpu
    cache_images_type: float32
    camera_res_scale_factor: 1.0
    data: null
    dataparser: !!python/object:atlasgs_ns.data.dataparser.AtlasGSDataParserConfig
      _target: !!python/name:atlasgs_ns.data.dataparser.AtlasGSDataParser ''
      auto_scale_poses: true
      center_method: poses
      data: !!python/object/apply:pathlib.PosixPath []
      depth_seed_cell_m: 0.05
      depth_seed_max_error: 0.1
      depth_seed_stride: 0
      downscale_factor: 1
      eval_interval: 8
      eval_mode: interval
      load_depth_priors: true
      load_normal_priors: true
      load_semantics: true
      orientation_method: up
      scene_scale: 1.0
    eval_image_indices: !!python/tuple
    - 0
    eval_num_images_to_sample_from: -1
    eval_num_times_to_repeat_images: -1
    fps_reset_every: 100
    images_on_gpu: false
    masks_on_gpu: false
    max_thread_workers: null
    train_cameras_sampling_seed: 42
    train_cameras_sampling_strategy: random
  model: !!python/object:atlasgs_ns.model.atlasgs_model.AtlasGSModelConfig
    _target: !!python/name:atlasgs_ns.model.atlasgs_model.AtlasGSModel ''
    background_color: random
    collider_params:
      far_plane: 6.0
      near_plane: 2.0
    compile_surfel_math: false
    enable_collider: false
    eval_num_rays_per_chunk: 4096
    feature_dim: 32
    frustum_margin: 0.15
    growth: !!python/object:atlasgs_ns.model.anchor_growth.GrowthConfig
      grad_threshold: 0.0002
      interval: 100
      level_size_factor: 4
      levels: 3
      max_anchors: 2000000
      min_opacity: 0.005
      min_visible_fraction: 0.4
      start_step: 1500
      stop_step: 20000
    loss_coefficients:
      rgb_loss_coarse: 1.0
      rgb_loss_fine: 1.0
    losses: !!python/object:atlasgs_ns.model.atlasgs_model.LossWeights
      compile: true
      depth: 0.25
      depth_norm: l2
      depth_start: 0
      distortion: 0.01
      distortion_start: 3000
      normal: 0.1
      normal_consistency: 0.05
      normal_consistency_start: 7000
      normal_start: 0
      semantic: 1.0
      ssim_lambda: 0.2
    max_initial_scale_voxels: 3.0
    mlp_width: 32
    near_plane: 0.01
    offsets_per_anchor: 10
    prompt: null
    rasterizer_backend: auto
    scene_kind: indoor
    seed: 0
    semantic_dim: 32
    semantic_pass: merged
    structure: !!python/object:atlasgs_ns.model.structure.StructureConfig
      enabled: true
      init: !!python/object:atlasgs_ns.atlanta.init.PlaneInitConfig
        max_points_per_class: 100000
        min_ceiling_points: 15
        min_floor_points: 30
        min_gaussian_probability: 0.5
        min_inlier_fraction: 0.2
        ransac_backend: auto
        ransac_iterations: 1000
        ransac_threshold_m: 0.02
        reinit_angle_deg: 30.0
        reinit_offset_m: 0.1
        seed: 0
      reinit_every: 2000
      start_2d: 20000
      start_3d: 7000
      use_2d: true
      weight: 0.1
    voxel_size_m: 0.01
project_name: nerfstudio-project
prompt: null
relative_model_dir: !!python/object/apply:pathlib.PosixPath
- nerfstudio_models
save_only_latest_checkpoint: true
start_paused: false
steps_per_eval_all_images: 40000
steps_per_eval_batch: 0
steps_per_eval_image: 500
steps_per_save: 5000
timestamp: '{timestamp}'
use_grad_scaler: false
viewer: !!python/object:nerfstudio.configs.base_config.ViewerConfig
  camera_frustum_scale: 0.1
  default_composite_depth: true
  image_format: jpeg
  jpeg_quality: 75
  make_share_url: false
  max_num_display_images: 512
  num_rays_per_chunk: 32768
  quit_on_train_completion: false
  relative_log_filename: viewer_log_filename.txt
  websocket_host: 0.0.0.0
  websocket_port: null
  websocket_port_default: 7007
vis: viewer
