site_name: soibag
site_description: Dual-arm robotic bagging with constraint-aware SOI planning
repo_url: ""
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
extra_css:
  - stylesheets/extra.css
# the tutorials' recorded outputs under their blocks (tools/gen_docs.py records them)
hooks:
  - tools/mkdocs_hooks.py
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocs-jupyter:
      # docs/notebook.ipynb is examples/notebook.ipynb with its outputs stored by
      # tools/gen_docs.py: rendered as it is, never executed by the build
      include: ["notebook.ipynb"]
      execute: false
      include_source: true
      ignore_h1_titles: true
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
# The API in the pipeline's order (DESIGN.md): estimation, SOI generation, planning,
# motion, the loop, hardware, the simulator, benchmarks; then what every stage shares.
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide: guide.md
  - Tutorials:
      - tutorials/estimation.md
      - tutorials/soi.md
      - tutorials/planning.md
      - tutorials/control.md
  - Examples:
      - Scripts and their figures: examples.md
      - The notebook: notebook.ipynb
  - Embedding in a robot stack: embedding.md
  - Extending: extending.md
  - Conventions: conventions.md
  - API:
      - Estimation:
          - soibag.perception — RGB-D rim perception: api/perception.md
          - soibag.spr_gmm — SOI state estimation: api/spr_gmm.md
          - soibag.stable_projection — the stable projection: api/stable_projection.md
          - soibag.perimeter — measuring the rim's perimeter: api/perimeter.md
      - SOI generation:
          - soibag.ellipse_fit — the bagging SOI: api/ellipse_fit.md
      - Planning:
          - soibag.scene — the collision scene: api/scene.md
          - soibag.planning — SOI planning: api/planning.md
          - soibag.cbirrt — the generic CBiRRT: api/cbirrt.md
      - Motion:
          - soibag.broyden — the deformation Jacobian: api/broyden.md
          - soibag.mpc — shape model-predictive control: api/mpc.md
          - soibag.control — the controller seam: api/control.md
          - soibag.servo — IBVS and SSVS baselines: api/servo.md
      - The loop:
          - soibag.loop — the closed loop: api/loop.md
          - soibag.pipeline — the pipeline's names: api/pipeline.md
      - Hardware:
          - soibag.hardware.protocols — arm and camera protocols: api/hardware_protocols.md
          - soibag.hardware.safety — safety limits: api/safety.md
          - soibag.hardware — CR5 and RealSense drivers: api/hardware.md
      - Simulator:
          - soibag.sim — the bag simulator and its camera: api/sim.md
          - soibag.synthetic — synthetic rims: api/synthetic.md
          - soibag.scenarios — reproducible set-ups: api/scenarios.md
      - Benchmarks:
          - soibag.benchmarks — the benchmarks: api/benchmarks.md
      - Shared by every stage:
          - soibag.frames — frames and rings: api/frames.md
          - soibag.geometry — ellipses, boxes, polygons: api/geometry.md
          - soibag.objects — the object catalogue: api/objects.md
          - soibag.errors — exceptions and warnings: api/errors.md
          - soibag.plot — figures: api/plot.md
