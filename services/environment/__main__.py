from services.environment.cli import env_main

raise SystemExit(env_main())
