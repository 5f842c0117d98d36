from services.coordinator.cli import coordinator_main

raise SystemExit(coordinator_main())
