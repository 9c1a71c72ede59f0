"""`gaussianad-data`: the data commands (synth, check, build-occ, shard, verify, inspect, show, score).

Each sub-command lives in its own module and is a thin front end: it validates paths and options
and calls one library function.
"""

from __future__ import annotations

from cli.app import new_app

app = new_app("GaussianAD data toolkit: synthetic world, occupancy labels, shards, pictures.", no_args_is_help=True)


def _register() -> None:
    from cli import (
        cmd_build_occ,
        cmd_check,
        cmd_inspect,
        cmd_score,
        cmd_shard,
        cmd_show,
        cmd_synth,
        cmd_verify,
    )

    app.command("synth")(cmd_synth.synth)
    app.command("check")(cmd_check.check)
    app.command("show")(cmd_show.show)
    app.command("shard")(cmd_shard.shard)
    app.command("verify")(cmd_verify.verify)
    app.command("inspect")(cmd_inspect.inspect)
    app.command("build-occ")(cmd_build_occ.build_occ)
    app.command("score")(cmd_score.score)


_register()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
