site_name: pcflow
site_description: Point-cloud RGB-D world models (FlowDreamer) for robot manipulation
docs_dir: docs
site_dir: outputs/site
strict: true
theme:
  name: mkdocs
nav:
  - Home: index.md
  - Install: install.md
  - Architecture: architecture.md
  - Guides:
      - Geometry: geometry.md
      - Data: data.md
      - Simulation: sim.md
      - Robosuite tasks: robosuite.md
      - Backbones: backbones.md
      - World model: world_model.md
      - Training: training.md
      - Planning: planning.md
      - Viewer and dream mode: viewer.md
      - Shipped models: zoo.md
      - Reliability: reliability.md
  - Results:
      - Results: results.md
      - Benchmarks: benchmarks.md
      - Notes:
          - Index: notes/README.md
          - "2026-12-24 Earlier results": notes/2026-12-24-earlier-results.md
          - "2026-12-24 Shipped models, and the previous flow in planning": notes/2026-12-24-shipped-models.md
          - "2026-12-24 More tries at the default budget": notes/2026-12-24-more-tries-default-budget.md
          - "2026-12-22 The blocks' transitions drawn more often, on crops": notes/2026-12-22-block-oversampling-on-crops.md
          - "2026-12-22 Crops around what moves": notes/2026-12-22-crops.md
          - "2026-12-22 Mirror augmentation and mirror averaging": notes/2026-12-22-mirror.md
          - "2026-12-22 The blocks at the goal": notes/2026-12-22-blocks-at-the-goal.md
          - "2026-12-21 More data and more steps on push's blocks": notes/2026-12-21-more-data-more-steps.md
          - "2026-12-21 What limits stage 1 on push's blocks": notes/2026-12-21-what-limits-push-blocks.md
          - "2026-12-21 The previous step's flow on drawer": notes/2026-12-21-previous-flow-drawer.md
          - "2026-12-21 Action history on drawer, and warping": notes/2026-12-21-drawer-action-history-warping.md
          - "2026-12-18 The drawer at twice the budget": notes/2026-12-18-drawer-twice-the-budget.md
          - "2026-12-18 MinkNet, and the flow-warped frame": notes/2026-12-18-minknet-warped-context.md
          - "2026-12-18 Carried colours and rollout training": notes/2026-12-18-carried-colours-rollout-training.md
          - "2026-12-18 The denoiser's attention heads": notes/2026-12-18-attention-heads-noise.md
          - "2026-12-18 Stage 1 in a rollout": notes/2026-12-18-stage1-in-a-rollout.md
          - "2026-12-18 Rollouts that do not drift, and drawer": notes/2026-12-18-no-drift-drawer-ablation.md
          - "2026-12-15 Learned dynamics": notes/2026-12-15-learned-dynamics.md
          - "2026-12-15 Visual planning with the learned stage 1": notes/2026-12-15-visual-planning.md
          - "2026-12-15 Training on estimated flow": notes/2026-12-15-estimated-flow.md
          - "2026-12-15 Robosuite-push": notes/2026-12-15-robosuite-push.md
          - "2026-12-13 The first ablation, inside the plateau": notes/2026-12-13-first-ablation.md
  - API reference:
      - "Base: errors, files, progress, the training loop, registries": api/base.md
      - Geometry: api/geometry.md
      - Metrics: api/metrics.md
      - Data: api/data.md
      - Simulation: api/sim.md
      - Flow backbones: api/backbones.md
      - World models: api/models.md
      - Training: api/training.md
      - Planning: api/planning.md
      - Visualisation: api/viz.md
      - Jobs and the command line: api/jobs.md
validation:
  # the guides link to source files and scripts outside docs/ on purpose (they open on GitHub)
  links:
    not_found: info
    unrecognized_links: info
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
