from convitac.cli import main

raise SystemExit(main())
