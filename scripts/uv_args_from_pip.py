"""The pip settings uv needs, as uv's command-line flags, one per line (flag, then value; "true"
for --no-index, which takes none).

uv reads no pip configuration, so `scripts/setup.sh` hands it what `pip install` would use here:
the options of pip's own install command after pip has read its configuration files and PIP_*
variables (pip's parser, so its precedence and its handling of empty values hold). A setting that
changes what pip installs or how it connects and has no mapping here exits with status 3 and says
which, and setup.sh lets pip install instead. Run with the .venv's Python:
    .venv/bin/python scripts/uv_args_from_pip.py
"""

import sys

from pip._internal.commands import create_command

# pip install's option (its parsed name) -> uv's flag; lists give one flag a value.
LISTS = {
    "extra_index_urls": "--extra-index-url",
    "find_links": "--find-links",
    "constraints": "--constraints",
    "trusted_hosts": "--allow-insecure-host",
}
# Settings uv would not get from this script: only their defaults are allowed.
UNMAPPED = {"client_cert": None, "proxy": "", "pre": False, "require_hashes": False}


def main() -> int:
    options, _ = create_command("install").parse_args([])
    given = {
        name: getattr(options, name)
        for name in UNMAPPED
        if getattr(options, name) not in (UNMAPPED[name], None)
    }
    control = options.format_control
    if control.no_binary or control.only_binary:
        given["no-binary / only-binary"] = f"{sorted(control.no_binary)} / {sorted(control.only_binary)}"
    if given:
        print(f"pip's configuration sets {given}, which this set-up does not hand to uv", file=sys.stderr)
        return 3
    lines = ["--index-url", options.index_url]
    for name, flag in LISTS.items():
        for value in getattr(options, name) or []:
            lines += [flag, value]
    if options.no_index:
        lines += ["--no-index", "true"]
    if options.cert:
        lines += ["--cert", options.cert]  # setup.sh passes it as SSL_CERT_FILE
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
