name: napari-vlfe
display_name: Volumetric light-field excitation
contributions:
  commands:
    - id: napari-vlfe.setup_widget
      python_name: napari_vlfe.widgets._setup_widget:OpticalSetupWidget
      title: Optical set-up and sampling
  widgets:
    - command: napari-vlfe.setup_widget
      display_name: Optical set-up
