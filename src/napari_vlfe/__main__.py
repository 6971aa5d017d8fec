from napari_vlfe.cli import main

raise SystemExit(main())
