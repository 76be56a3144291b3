# buf lint configuration of the capsubot.v1 API (run by .ci/run: `buf lint` in proto/).
version: v2
modules:
  - path: .
lint:
  use:
    - STANDARD
breaking:
  use:
    - FILE
