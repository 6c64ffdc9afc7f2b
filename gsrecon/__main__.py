from gsrecon.cli import main

raise SystemExit(main())
