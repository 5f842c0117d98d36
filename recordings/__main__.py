from recordings.cli import record_main

raise SystemExit(record_main())
