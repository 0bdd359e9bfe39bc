name: lfdeconv
display_name: lfdeconv
contributions:
  commands:
    - id: lfdeconv.read
      title: Open an lfdeconv series store or TIFF
      python_name: lfdeconv.interop.napari.reader:napari_get_reader
    - id: lfdeconv.calibrate
      title: Calibrate lenslets
      python_name: lfdeconv.interop.napari.calibrate:CalibrateWidget
    - id: lfdeconv.reconstruct
      title: Reconstruct
      python_name: lfdeconv.interop.napari.reconstruct:ReconstructWidget
    - id: lfdeconv.series
      title: Series
      python_name: lfdeconv.interop.napari.reconstruct:SeriesWidget
    - id: lfdeconv.sample_guv
      title: Load the vesicle (GUV) sample
      python_name: lfdeconv.interop.napari.sample:guv_sample
  readers:
    - command: lfdeconv.read
      filename_patterns: ["*.zarr", "*.tif", "*.tiff"]
      accepts_directories: true
  widgets:
    - command: lfdeconv.calibrate
      display_name: Calibrate lenslets
    - command: lfdeconv.reconstruct
      display_name: Reconstruct
    - command: lfdeconv.series
      display_name: Series
  sample_data:
    - command: lfdeconv.sample_guv
      key: guv
      display_name: Vesicle (GUV), raw frame and white image
