from sam3d.demo.run import main

raise SystemExit(main())
