# yaml-language-server: $schema=docs/experiments.schema.json
# The Stereo Anything experiment (Guo et al.): fine-tune one model per labelled training dataset from a common
# SceneFlow-pretrained model, evaluate each zero-shot on KITTI 2012/2015, Middlebury (MiddEval3 H) and ETH3D,
# rank the datasets by the mean of the four headline errors, then train the cumulative mixes MIX_1..MIX_11.
#
# Edit the roots below to where the datasets are on your disk (relative paths are relative to this file), and
# the schedules to your budget. `orchestrate rank`, then `orchestrate mix --up-to 11`, then `orchestrate report`.
experiment: stereo-anything
description: Zero-shot ranking of labelled stereo datasets and their cumulative mixes (paper protocol).
revision: 0          # change to recompute everything on purpose (the key of every node includes it)
seed: 0
# replicates: 3      # seed replicates of every fine-tune (replicate 0 keeps the seed): the ranking uses their
                     # means, rank prints the noise ceiling; budget simulate scores against the other replicates
protocol: stereo-anything

# NMRF-Stereo on a Swin-T backbone: the model the paper ranks datasets with (its SF baseline, 13.99, is this model).
# Its recipe per node kind, and where each value comes from: docs/RECIPE.md.
model:
  name: nmrf-swint
  args: {}
  # args: {backbone_weights: checkpoints/swin_tiny_patch4_window7_224.pth}   # upstream's ImageNet start (docs/RECIPE.md)
  # An external code base instead (OpenStereo, your own): both templates, argument lists with placeholders
  # {train_list} {init} {iters} {out} / {images_list} {pred_dir} {checkpoint}.
  # train_command: [python, tools/train.py, --list, "{train_list}", --init, "{init}", --iters, "{iters}", --out, "{out}"]
  # predict_command: [python, tools/predict.py, --ckpt, "{checkpoint}", --list, "{images_list}", --out, "{pred_dir}"]

# The paper's model ablation (SF-only vs MIX per model) as one experiment: replace `model:` by a list. The first
# model ranks the datasets (`rank` fine-tunes it once per dataset); every model gets its own SceneFlow baseline
# and, from that one ranking, its own MIX_1..MIX_K (`mix --up-to K`); the report's strategy table shows each
# model's SF-only and best-mix rows with the change. A model may bring its own SceneFlow checkpoint.
# models:
#   - {name: nmrf-swint, label: NMRF-SwinT}
#   - {name: lightstereo-s, label: LightStereo-S}
#   - {name: lightstereo-m, label: LightStereo-M}
#   - {name: lightstereo-l, label: LightStereo-L, pretrain: {checkpoint: checkpoints/lightstereo_l_sceneflow.ckpt}}

pretrain:
  label: SF
  # checkpoint: checkpoints/sceneflow.pt   # use a given SceneFlow model instead of training one
  dataset:
    name: SceneFlow
    label: SF
    format: sceneflow
    root: data/SceneFlow
    # The released configs: final render pass; FlyingThings3D TRAIN only (plus Monkaa and Driving), never TEST.
    options: {pass: final, params: {things_split: TRAIN}}
    metadata: {venue: CVPR16, indoor: true, outdoor: true, dynamic: true, video: true, dense: true, weather: false,
               accuracy: High, diversity: High, type: Syn, resolution: 960x540, baseline: 0.54 m, focal_length: "-",
               range: 0-10501, average: 53.9, median: 36}

# The 11 labelled training datasets, in the paper's table order; short labels are the mix table's columns.
train:
  - name: FoundationStereo
    label: FSD
    format: fsd
    root: data/FoundationStereo
    metadata: {venue: CVPR25, indoor: false, outdoor: true, dynamic: false, video: false, dense: true, weather: true,
               accuracy: High, diversity: High, type: Syn, resolution: 1280x720, baseline: "-", focal_length: "-",
               range: 1-700, average: 52.5, median: 39}
  - name: StereoCarla
    label: SC
    format: stereocarla
    root: data/StereoCarla
    metadata: {venue: ArXiv25, indoor: false, outdoor: true, dynamic: true, video: true, dense: true, weather: true,
               accuracy: High, diversity: High, type: Syn, resolution: 1600x900, baseline: 10-300 cm,
               focal_length: 1385.6 px, range: 0-3318, average: 80.8, median: 31}
  - name: TartanAir
    label: Tar
    format: tartanair
    root: data/TartanAir
    metadata: {venue: IROS20, indoor: true, outdoor: true, dynamic: true, video: true, dense: true, weather: false,
               accuracy: High, diversity: High, type: Syn, resolution: 640x480, baseline: "-", focal_length: "-",
               range: 0-499, average: 21.0, median: 13}
  - name: CREStereo
    label: CRE
    format: crestereo
    root: data/CREStereo
    metadata: {venue: CVPR22, indoor: true, outdoor: true, dynamic: false, video: false, dense: true, weather: false,
               accuracy: High, diversity: High, type: Syn, resolution: 1920x1080, baseline: "-", focal_length: "-",
               range: 0-2048, average: 15.2, median: 8}
  - name: Spring
    label: SP
    format: spring
    root: data/Spring
    metadata: {venue: CVPR23, indoor: false, outdoor: true, dynamic: true, video: true, dense: true, weather: false,
               accuracy: High, diversity: Low, type: Syn, resolution: 1920x1080, baseline: 6.5 cm, focal_length: "-",
               range: 0-554, average: 38.1, median: 19}
  - name: Sintel
    label: ST
    format: sintel
    root: data/Sintel
    options: {pass: final}   # the released configs train on Sintel's final pass
    metadata: {venue: ECCV12, indoor: true, outdoor: true, dynamic: true, video: true, dense: true, weather: false,
               accuracy: High, diversity: Med, type: Syn, resolution: 1024x436, baseline: 0.1 m, focal_length: "-",
               range: 0-972, average: 66.5, median: 25}
  - name: DynamicReplica
    label: DR
    format: dynamicreplica
    root: data/DynamicReplica
    metadata: {venue: CVPR23, indoor: true, outdoor: false, dynamic: true, video: true, dense: true, weather: false,
               accuracy: High, diversity: Low, type: Syn, resolution: 1280x720, baseline: 4-30 cm, focal_length: "-",
               range: 3-656, average: 62.7, median: 48}
  - name: FallingThings
    label: FT
    format: fallingthings
    root: data/FallingThings
    metadata: {venue: CVPRW18, indoor: true, outdoor: true, dynamic: false, video: false, dense: true, weather: false,
               accuracy: High, diversity: Low, type: Syn, resolution: 960x540, baseline: 6 cm, focal_length: 768.2 px,
               range: 7-461, average: 35.2, median: 34}
  - name: InStereo2K
    label: I2K
    format: instereo2k
    root: data/InStereo2K
    metadata: {venue: SCIS20, indoor: true, outdoor: false, dynamic: false, video: false, dense: false,
               weather: false, accuracy: Low, diversity: Low, type: LiDAR, resolution: 1080x860, baseline: 10 cm,
               focal_length: 8 mm, range: 0-328, average: 78.4, median: 74}
  - name: VKITTI2
    label: VK2
    format: vkitti2
    root: data/VKITTI2
    metadata: {venue: ArXiv20, indoor: false, outdoor: true, dynamic: true, video: true, dense: true, weather: false,
               accuracy: High, diversity: Mid, type: Syn, resolution: 1242x375, baseline: 0.54 m, focal_length: 725 px,
               range: 0-411, average: 30.1, median: 25}
  - name: UnrealStereo4K
    label: U4K
    format: unrealstereo4k
    root: data/UnrealStereo4K
    metadata: {venue: CVPR21, indoor: true, outdoor: true, dynamic: false, video: false, dense: true, weather: false,
               accuracy: High, diversity: High, type: Syn, resolution: 3840x2160, baseline: 0.2 m/0.5 m,
               focal_length: "-", range: 0-1515, average: 175.3, median: 135}

# Zero-shot benchmarks, in the paper's column order, with their headline metric (percent, lower is better).
benchmarks:
  - name: KITTI2012
    label: K12
    format: kitti12
    root: data/KITTI2012
    benchmark: kitti12
    metric: d1
    metadata: {venue: CVPR12, indoor: false, outdoor: true, dynamic: true, video: true, dense: false, weather: false,
               accuracy: Med, diversity: Low, type: LiDAR, resolution: 1242x375, baseline: 0.54 m,
               focal_length: 720 px, range: 4-232, average: 40.1, median: 38}
  - name: KITTI2015
    label: K15
    format: kitti15
    root: data/KITTI2015
    benchmark: kitti15
    metric: d1
    metadata: {venue: CVPR15, indoor: false, outdoor: true, dynamic: true, video: true, dense: false, weather: false,
               accuracy: Med, diversity: Low, type: LiDAR, resolution: 1242x375, baseline: 0.54 m,
               focal_length: 520 px, range: 4-230, average: 35.2, median: 33}
  - name: Middlebury
    label: Midd
    format: middlebury
    root: data/MiddEval3
    options: {resolution: H}
    benchmark: middlebury
    metric: bad2
    metadata: {venue: GCPR14, indoor: true, outdoor: false, dynamic: false, video: false, dense: false,
               weather: false, accuracy: High, diversity: Low, type: Structured light, resolution: ~6 Mpx,
               baseline: 140-400 mm, focal_length: 1100-3600 px, range: 15-323, average: 72.5, median: 63}
  - name: ETH3D
    label: E3D
    format: eth3d
    root: data/ETH3D
    benchmark: eth3d
    metric: bad1
    metadata: {venue: CVPR17, indoor: true, outdoor: true, dynamic: false, video: true, dense: false, weather: false,
               accuracy: High, diversity: Low, type: LiDAR, resolution: ~0.3 Mpx, baseline: 59.5-60.4 mm,
               focal_length: 529-712 px, range: 0-62, average: 13.7, median: 10}

# The paper's schedules: global batch 16; AdamW, OneCycle, lr 1e-3 for SceneFlow (the released config: 2.4e-3),
# 5e-4 for fine-tuning. Gradient clipping (released configs; docs/RECIPE.md): by value 0.1 for SceneFlow and the
# mixes, by norm 1.0 for single-dataset fine-tunes; change it per schedule with clip: {mode: value|norm|none, max: X}.
schedule:
  pretrain: {iters: 200000, batch_size: 16, lr: 1.0e-3, crop: [352, 640], checkpoint_every: 5000}
  finetune: {iters: 31250, batch_size: 16, lr: 5.0e-4, crop: [352, 640], checkpoint_every: 2500}
  mix:      {iters: 81000, batch_size: 16, lr: 5.0e-4, crop: [352, 640], checkpoint_every: 2500}

evaluation:
  save_predictions: [kitti15, middlebury]   # kept for the report's qualitative figure

executor:
  kind: local        # or slurm (see the README)
  # gpus: 8          # per training run (DDP); default: every GPU of this machine (0 without any: the CPU, in
                     # slots of 2+ threads); on Slurm default 1. 0 trains on the CPU even where GPUs are
  lease_seconds: 120

store:
  url: null          # default sqlite:///results/experiments.db; any SQLAlchemy URL (postgresql+psycopg://...)
