from course_lib.train.command import main

raise SystemExit(main())
