name: hdrsff
display_name: hdrsff
contributions:
  commands:
    - id: hdrsff.read
      python_name: hdrsff.napari._reader:get_reader
      title: Open a focal stack or an hdrsff output folder
    - id: hdrsff.write_depth
      python_name: hdrsff.napari._writer:write_depth
      title: Save the depth map as a float32 height TIFF
    - id: hdrsff.reconstruct_widget
      python_name: hdrsff.napari._widget:ReconstructWidget
      title: Reconstruct
    - id: hdrsff.measure_widget
      python_name: hdrsff.napari._measure:MeasureWidget
      title: Measure a height profile
  readers:
    - command: hdrsff.read
      filename_patterns: ["*.csv", "*.tif", "*.tiff", "*.zarr"]
      accepts_directories: true
  writers:
    - command: hdrsff.write_depth
      layer_types: ["image"]
      filename_extensions: [".tiff", ".tif"]
      display_name: height TIFF (float32, um)
  widgets:
    - command: hdrsff.reconstruct_widget
      display_name: Reconstruct
    - command: hdrsff.measure_widget
      display_name: Measure
