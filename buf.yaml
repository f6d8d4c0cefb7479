# buf configuration (https://buf.build/docs/configuration/v2/buf-yaml). Lint with `bash tools/buf/lint.sh`,
# which uses the buf version pinned in tools/buf/package.json.
#
# The proto is a pinned contract (robots in the field speak it): names that exist in it must not change. If a
# future buf release or rule change reports a finding on an EXISTING name, add an `except` / `ignore_only` entry
# for that rule and file here, with a comment saying which pinned name it covers, rather than renaming. New
# names must pass STANDARD as is. At buf 1.76.0 the proto has no findings, so there are no exceptions.
version: v2
modules:
  - path: proto
lint:
  use:
    - STANDARD
breaking:
  use:
    - FILE
