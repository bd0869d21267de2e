#!/bin/sh
# Container entrypoint. Inside a container the viewer must bind 0.0.0.0 to be reachable through a published port,
# and a non-loopback bind needs a token (SECURITY.md). Without OPENGS_VIEWER_TOKEN / OPENGS_EDITOR_TOKEN in the
# environment (and without --no-auth in the command) this generates a viewer token for this run, prints it with how
# to open the viewer and how to pass your own, and runs the command (CMD) with it in the environment.
set -eu
case " $* " in
  *" --no-auth "*) exec "$@" ;;
  *" demo "* | *" serve "*) ;;
  *) exec "$@" ;;  # not the viewer (e.g. docker run IMAGE opengs-fusion map ...): no token needed
esac
if [ -z "${OPENGS_VIEWER_TOKEN:-}" ] && [ -z "${OPENGS_EDITOR_TOKEN:-}" ]; then
  OPENGS_VIEWER_TOKEN=$("${PYTHON:-python}" -c 'import secrets; print(secrets.token_urlsafe(24))')
  export OPENGS_VIEWER_TOKEN
  cat <<MSG
OpenGS-Fusion: no OPENGS_VIEWER_TOKEN given, generated one for this run:

    $OPENGS_VIEWER_TOKEN

Open the viewer at the published port (e.g. http://127.0.0.1:8080/) and enter it once (a cookie keeps it).
To choose your own token:  docker run -e OPENGS_VIEWER_TOKEN=<8-256 chars of A-Za-z0-9._~-> -p 127.0.0.1:8080:8080 IMAGE
Read-only viewers next to editors: also pass -e OPENGS_EDITOR_TOKEN=<another token> (see SECURITY.md).

MSG
else
  echo "OpenGS-Fusion: token(s) from OPENGS_VIEWER_TOKEN / OPENGS_EDITOR_TOKEN; the page asks for one"
fi
exec "$@"
