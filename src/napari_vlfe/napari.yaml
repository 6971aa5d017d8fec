name: napari-vlfe
display_name: Volumetric light-field excitation
contributions:
  commands:
    - id: napari-vlfe.setup_widget
      python_name: napari_vlfe.widgets._setup_widget:OpticalSetupWidget
      title: Optical set-up and sampling
    - id: napari-vlfe.get_reader
      python_name: napari_vlfe._reader:get_reader
      title: Open a raw light-field frame
  widgets:
    - command: napari-vlfe.setup_widget
      display_name: Optical set-up
  readers:
    - command: napari-vlfe.get_reader
      filename_patterns: ["*.tif", "*.tiff", "*.png"]
      accepts_directories: false
