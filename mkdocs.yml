site_name: dmpc-agentd
site_description: Distributed MPC formation control for quadrotor fleets, one agent daemon per drone
docs_dir: docs
site_dir: out/site
strict: true
use_directory_urls: false

theme:
  name: material
  features:
    - navigation.sections
    - navigation.tracking
    - navigation.top
    - navigation.indexes
    - navigation.footer
    - toc.follow
    - search.highlight
    - search.suggest
    - content.code.copy
  palette:
    - media: "(prefers-color-scheme: light)"
      scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - media: "(prefers-color-scheme: dark)"
      scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

plugins:
  - search

hooks:
  - docs/hooks/cli_reference.py
  - docs/hooks/config_reference.py

exclude_docs: |
  hooks/

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - tables
  - attr_list
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: false
  - pymdownx.inlinehilite

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Simulating missions: guides/simulating.md
      - Running a fleet: guides/fleet.md
      - Drivers and simulated vehicles: guides/vehicles.md
      - Several machines with mutual TLS: guides/machines.md
      - PX4 vehicles: guides/px4.md
      - Parrot Bebop 2: guides/bebop.md
      - Recording, replay and Foxglove: guides/recording.md
      - Faults: guides/faults.md
  - The controller:
      - The controller: controller/controller.md
      - Where we differ from the thesis: controller/thesis.md
      - Measurements behind design choices: controller/measurements.md
      - Safety, the separating planes: safety.md
      - "The moving formation: paths, leaders, followers": controller/moving.md
  - Reference:
      - Mission files: reference/mission.md
      - Machine files: reference/machine.md
      - Commands: reference/commands.md
      - CLI reference: reference/cli.md
      - Wire messages: reference/wire.md
      - Conventions: reference/conventions.md
  - Results:
      - Overview: results/index.md
      - Table 4.1: results/table41.md
      - Generalization: results/generalization.md
      - "Generalization: the whole table": results/generalization/table.md
      - "The thesis's missions: polygon, post, Bebops": results/thesis-missions.md
      - Dynamic simulation: results/dynamic.md
      - Moving formations: results/moving.md
      - The daemons in real time: results/realtime.md
      - Latency and QP backends: results/latency.md
      - Fault matrix: results/faults.md
      - Fuzzing: results/fuzzing.md
