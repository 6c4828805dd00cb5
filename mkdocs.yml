site_name: datasetequity
site_description: Find appearance imbalance in a computer-vision training set and correct for it in training.
docs_dir: docs
site_dir: site
strict: true
theme:
  name: readthedocs
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Quickstart (KITTI, COCO): quickstart.md
  - User guide:
      - Concepts: guide/concepts.md
      - Command line: guide/command-line.md
      - Datasets: guide/datasets.md
      - Objects: guide/objects.md
      - Exports for training code: guide/exports.md
      - Python API: guide/python.md
      - Training with the weights: guide/training.md
      - The output folder: guide/output.md
      - The report: report.md
      - Bad inputs, kills and concurrent runs: guide/reliability.md
      - Other embedding models: backends.md
      - Ray: ray.md
  - Recipes:
      - Plain loop: recipes/plain_loop.md
      - Lightning: recipes/lightning.md
      - detectron2 / DD3D: recipes/detectron2_dd3d.md
      - mmdetection3d head: recipes/mmdet3d_head.md
      - Object boxes: recipes/object_boxes.md
      - FiftyOne: recipes/fiftyone.md
  - Reference:
      - Options and flags: options.md
      - Python API reference: reference/api.md
      - The method: method.md
      - Defaults, and why: guide/defaults.md
  - Evidence:
      - Results: evidence.md
      - Performance: guide/speed.md
      - Performance details: performance.md
  - Contributing: contributing.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            members_order: source
