from guide_bench.cli import main

raise SystemExit(main())
