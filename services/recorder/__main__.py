from services.recorder.cli import record_main

raise SystemExit(record_main())
