"""How help reads: the command classes every kinfuse command uses, and the global options that
every subcommand also accepts.

Why this exists: typer's rich help panels (0.28 and 0.29, the versions measured) render
- with 0.29 (which vendors its own click, `typer._click`), every flag with its type as a metavar
  (`--quiet -q <bool>`): the rich panel asks each option's `display_type_rich()`, which only
  skips options with an explicit metavar, never flags (its plain-text `get_help_record` does
  skip them); 0.28 does not, and pyproject.toml pins typer < 0.29 for start-up time (0.29's
  pydantic layer costs +0.7-0.8 s a command, benchmarks/DECISIONS.md);
- with both, usage lines that wrap required arguments in braces and repeat a list's ellipsis
  (`{streams}...`, `[[FILE.mkv]...]...`);
- with both, paragraphs after the first with the docstring's own line breaks, so at any width
  other than the source's they come out ragged; and dedented as one block, so an example block
  right after the first paragraph loses its indentation.
The fix is here, in the classes (no per-option workarounds): a flag gets an empty metavar (the
panel prints nothing for it), the usage line is click's (`STREAM...`, `[FILE.mkv]...`), and
help paragraphs are reflowed unless they start with click's `\\b` (no-rewrap) marker, which
examples use so that each command stays on its own line and can be pasted.
"""

from __future__ import annotations

import copy

from typer.core import TyperArgument, TyperCommand, TyperOption

GLOBAL_PANEL = "Global options (before or after the subcommand)"
GLOBAL_OPTIONS = ("quiet", "verbose")  # the group's options that every subcommand also takes


def reflow(text: str | None) -> str | None:
    """Join the single line breaks of each paragraph; keep `\\b` paragraphs line by line."""
    if not text:
        return text
    import inspect

    paragraphs = inspect.cleandoc(text).split("\n\n")
    out = []
    for p in paragraphs:
        if p.startswith("\b"):
            out.append(p.lstrip("\b").strip("\n"))
        else:
            out.append(" ".join(line.strip() for line in p.splitlines()))
    if len(out) > 1:
        # typer dedents the text after the first paragraph as one block (inspect.cleandoc, which
        # ignores its first line): a leading blank line keeps an indented example block indented.
        out[1] = "\n" + out[1]
    return "\n\n".join(out)


def _fix_param(param) -> None:
    if isinstance(param, TyperOption) and (param.is_flag or param.count) and param.metavar is None:
        param.metavar = ""  # the rich panel prints the metavar instead of "<bool>": nothing
    if getattr(param, "help", None):
        param.help = reflow(param.help)


def _usage_piece(param: TyperArgument) -> str:
    """click's form: NAME, NAME... (required), [NAME], [NAME]... (optional)."""
    name = (param.metavar or param.name.upper()).removesuffix("...")
    if not param.required:
        name = f"[{name}]"
    return name + ("..." if param.nargs != 1 else "")


class HelpMixin:
    """Flags without metavars, click's usage line, reflowed help (see the module docstring)."""

    def _fix_help(self) -> None:
        self.help = reflow(self.help)
        self.epilog = reflow(self.epilog)
        for param in self.params:
            _fix_param(param)

    def get_help_option(self, ctx):
        option = super().get_help_option(ctx)
        if option is not None:
            _fix_param(option)
        return option


class KinfuseCommand(HelpMixin, TyperCommand):
    """Every subcommand: `@app.command("name", cls=KinfuseCommand)`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._fix_help()

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if isinstance(param, TyperArgument):
                pieces.append(_usage_piece(param))
            else:
                pieces.extend(param.get_usage_pieces(ctx))
        return pieces


def _set_state(name: str):
    def callback(ctx, param, value):
        if value:  # a flag given after the subcommand adds to one given before it, never clears it
            from kinfuse.cli import console, logsetup

            console.state[name] = True
            logsetup.configure()
        return value

    return callback


def add_global_options(group_params: list, command) -> None:
    """Give `command` its own copy of the group's global flags (`kinfuse fuse -q ...`), shown in
    their own panel; the copies set the same console state as the group's."""
    have = {o for p in command.params for o in (*p.opts, *p.secondary_opts)}
    for param in group_params:
        if param.name not in GLOBAL_OPTIONS or have.intersection(param.opts):
            continue
        twin = copy.copy(param)
        twin.expose_value = False  # the command's function does not take it
        twin.callback = _set_state(param.name)
        twin.rich_help_panel = GLOBAL_PANEL
        command.params.append(twin)
