from services.agent.cli import main

raise SystemExit(main())
