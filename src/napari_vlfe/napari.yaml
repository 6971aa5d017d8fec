name: napari-vlfe
display_name: napari-vlfe volumetric light-field excitation
contributions:
  commands:
    - id: napari-vlfe.workspace
      python_name: napari_vlfe.widgets._workspace:Workspace
      title: Volumetric light-field excitation workspace
    - id: napari-vlfe.open_annotation
      python_name: napari_vlfe.widgets._workspace:open_annotation
      title: E/N/O annotation (napari-vlfe workspace, step 3)
    - id: napari-vlfe.open_reconstruction
      python_name: napari_vlfe.widgets._workspace:open_reconstruction
      title: Light-field focal stack and deconvolution (napari-vlfe workspace, step 2)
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
    - id: napari-vlfe.sample_microsphere_truth
      python_name: napari_vlfe._sample_data:microsphere_ground_truth
      title: Synthetic microsphere ground truth volume
  widgets:
    - command: napari-vlfe.workspace
      display_name: Workspace
  readers:
    - command: napari-vlfe.get_reader
      filename_patterns: ["setup.json", "metadata.txt", "*.lfc", "session.json"]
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
    - command: napari-vlfe.sample_microsphere_truth
      key: microspheres_truth
      display_name: Synthetic microsphere ground truth volume
  menus:
    napari/layers/segment:
      - command: napari-vlfe.open_annotation
    napari/layers/filter:
      - command: napari-vlfe.open_reconstruction
