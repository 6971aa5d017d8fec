name: napari-vlfe
display_name: Volumetric light-field excitation
contributions:
  commands:
    - id: napari-vlfe.setup_widget
      python_name: napari_vlfe.widgets._setup_widget:OpticalSetupWidget
      title: Optical set-up and sampling
    - id: napari-vlfe.calibration_widget
      python_name: napari_vlfe.widgets._imaging:CalibrationWidget
      title: Light-field import and calibration
    - id: napari-vlfe.reconstruction_widget
      python_name: napari_vlfe.widgets._imaging:ReconstructionWidget
      title: Focal stack and deconvolution
    - id: napari-vlfe.annotation_widget
      python_name: napari_vlfe.widgets._annotation:AnnotationWidget
      title: E/N/O annotation
    - id: napari-vlfe.mask_widget
      python_name: napari_vlfe.widgets._masks:MaskWidget
      title: Illumination mask
    - id: napari-vlfe.simulation_widget
      python_name: napari_vlfe.widgets._simulation:SimulationWidget
      title: Simulated excitation
    - id: napari-vlfe.device_dock
      python_name: napari_vlfe.widgets._device:DeviceDock
      title: DMD device
    - id: napari-vlfe.session_widget
      python_name: napari_vlfe.widgets._session:SessionWidget
      title: Save / open a session
    - id: napari-vlfe.get_reader
      python_name: napari_vlfe._reader:get_reader
      title: Open a raw light-field frame or a session
    - id: napari-vlfe.write_volume
      python_name: napari_vlfe._writer:write_volume
      title: Save a volume as OME-TIFF
    - id: napari-vlfe.write_dmd_frames
      python_name: napari_vlfe._writer:write_dmd_frames
      title: Save a mask as DMD frames
    - id: napari-vlfe.sample_guv
      python_name: napari_vlfe._sample_data:guv_lightfield
      title: GUV light field (MBL / napari-LF)
    - id: napari-vlfe.sample_microspheres
      python_name: napari_vlfe._sample_data:microsphere_lightfield
      title: Synthetic microsphere light field
  widgets:
    - command: napari-vlfe.setup_widget
      display_name: Optical set-up
    - command: napari-vlfe.calibration_widget
      display_name: 1 Light-field import and calibration
    - command: napari-vlfe.reconstruction_widget
      display_name: 2 Focal stack and deconvolution
    - command: napari-vlfe.annotation_widget
      display_name: 3 E/N/O annotation
    - command: napari-vlfe.mask_widget
      display_name: 4 Illumination mask
    - command: napari-vlfe.simulation_widget
      display_name: 5 Simulated excitation
    - command: napari-vlfe.device_dock
      display_name: 6 DMD device
    - command: napari-vlfe.session_widget
      display_name: Session
  readers:
    - command: napari-vlfe.get_reader
      filename_patterns: ["*.tif", "*.tiff", "*.png", "*.zarr", "*"]
      accepts_directories: true
  writers:
    - command: napari-vlfe.write_volume
      layer_types: ["image"]
      filename_extensions: [".ome.tif", ".ome.tiff"]
      display_name: OME-TIFF volume (um)
    - command: napari-vlfe.write_dmd_frames
      layer_types: ["image"]
      filename_extensions: [".png", ".tif", ".tiff"]
      display_name: DMD frames of a mask
  sample_data:
    - command: napari-vlfe.sample_guv
      key: guv
      display_name: GUV light field (MBL / napari-LF)
    - command: napari-vlfe.sample_microspheres
      key: microspheres
      display_name: Synthetic microsphere light field
  menus:
    napari/layers/segment:
      - command: napari-vlfe.annotation_widget
    napari/layers/filters:
      - command: napari-vlfe.reconstruction_widget
