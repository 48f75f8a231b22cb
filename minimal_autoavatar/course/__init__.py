"""The course around the method: exercises, learner editions, grading.

Nothing here is part of AutoAvatar; the method (`minimal_autoavatar`) never imports it.

    notebooks.py   exercise markers, learner notebooks (stubs), stripping, running a notebook
    exercises/     the ``check_*`` functions the notebooks call, one module per notebook,
                   and the points of each exercise (``POINTS``)
    editions.py    the learner and instructor zips to hand out
    grading.py     run learners' notebooks headless and grade every exercise
    export.py      the notebooks as assignments of nbgrader and otter-grader
    cli.py         ``python -m minimal_autoavatar.course build-learner | check-learner |
                   strip | editions | grade | export``
"""
