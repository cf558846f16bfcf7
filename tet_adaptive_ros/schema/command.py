"""``tet-adaptive schema``: print the schemas (generated documentation) or check a file against them.

Usage::

    tet-adaptive schema                      # every key of scene files, the simulation block, the
                                             # node's parameters and the tree file's members
    tet-adaptive schema simulation --format markdown
    tet-adaptive schema --check scene.yaml [--mesh PATH]   # validate without building
    tet-adaptive schema --check box.tree.npz               # validate a tree file completely
"""

import json
import sys
from pathlib import Path

from .docs import json_rows, markdown_table, sections, text_table
from .limits import MAX_LEAVES_ENV, set_max_leaves

SECTION_TITLES = {"scene": "Scene file", "simulation": "The simulation block (scene files and tree files)",
                  "node": "Node parameters", "tree": "Tree file members (.npz)"}
#: the sections of the README's generated table
README_SECTIONS = ("scene", "simulation", "tree")


def add_max_leaves_arg(p):
    """Add the ``--max-leaves N`` flag of the commands that build or load trees."""
    p.add_argument("--max-leaves", type=int, metavar="N",
                   help=f"refuse builds and tree files above N leaves (default 2000000, or ${MAX_LEAVES_ENV})")


def apply_max_leaves(args):
    """Apply a parsed ``--max-leaves`` (if the command has it) for the rest of the process."""
    if getattr(args, "max_leaves", None) is not None:
        set_max_leaves(args.max_leaves)


def add_schema_args(p):
    p.add_argument("sections", nargs="*", metavar="SECTION",
                   help=f"which schemas to print: {', '.join(SECTION_TITLES)} (default: all)")
    # no default here: --format given with --readme or --check is refused (_check_combination), not ignored
    p.add_argument("--format", choices=("text", "markdown", "json"), help="output format (default text)")
    p.add_argument("--readme", action="store_true", help="print the README's generated schema tables (markdown)")
    p.add_argument("--check", metavar="FILE", help="validate a scene YAML or a tree file (.npz) and exit")
    p.add_argument("--mesh", metavar="PATH", help="fills ${mesh} in a scene given to --check")
    add_max_leaves_arg(p)


def readme_section():
    """Generate the README's schema tables (markdown) from the declarations."""
    parts = []
    all_rows = sections()
    for name in README_SECTIONS:
        parts.append(f"#### {SECTION_TITLES[name]}\n\n{markdown_table(all_rows[name])}\n")
    return "\n".join(parts)


def check_file(path, mesh=None):
    """Validate a scene or tree file; returns a one-line summary (raises the package's errors).

    A ``mesh`` the file does not use is warned about on stderr (``cli.warn_unused_mesh``), and
    so is each setting of its ``simulation:`` block that has no effect (``cli.warn_ineffective``).
    """
    from ..cli import warn_ineffective, warn_unused_mesh
    from ..errors import InputError

    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        from ..scene import BoxBody, load_scene
        from ..schema.limits import estimate_build
        from ..sim.config import sim_config_from_dict
        variables = {"mesh": str(Path(mesh).expanduser().resolve())} if mesh else None
        scene = load_scene(path, variables=variables)
        warn_unused_mesh(path, mesh)
        sim_config_from_dict(scene.simulation)
        warn_ineffective(scene.simulation)
        if isinstance(scene.body, BoxBody):
            c = scene.body.cells
            size = estimate_build(6 * c[0] * c[1] * c[2], scene.levels).text()
        else:
            from ..build import mesh_path
            try:  # as build says it: a scene whose mesh is missing is not valid
                mesh_path(scene.body)
            except InputError as exc:  # named after the scene, as every other fault of it
                raise InputError(f"{path}: body.path: {exc}") from None
            plural = "s" if scene.levels != 1 else ""
            size = f"{scene.body.kind} body {scene.body.path.name}, {scene.levels} level{plural}"
        return f"{path}: valid scene '{scene.name}' ({size})"
    from ..tree import load_tree
    tree = load_tree(path)
    warn_unused_mesh(path, mesh)
    warn_ineffective(json.loads(tree.simulation or "{}"))
    plural = "s" if tree.n_levels != 1 else ""
    return (f"{path}: valid tree file ({tree.n_levels} level{plural}, {len(tree.tets)} tets, "
            f"{len(tree.rest_positions)} vertices, render mesh {len(tree.render_positions)} vertices)")


def _check_combination(args):
    """Refuse options the chosen output does not take (one line, exit 2), as build refuses --box with a mesh."""
    from ..errors import InputError

    if args.check and args.readme:
        raise InputError("schema: give --check FILE or --readme, not both")
    if args.mesh and not args.check:
        raise InputError("schema: --mesh fills ${mesh} in a scene given to --check; give --check SCENE too")
    what = None
    if args.check:
        what = "--check prints one line"
    elif args.readme:
        what = "--readme prints the README's markdown tables"
    if what and args.sections:
        raise InputError(f"schema: {what}: it takes no SECTION (got {' '.join(args.sections)})")
    if what and args.format and not (args.readme and args.format == "markdown"):
        raise InputError(f"schema: {what}: it takes no --format {args.format}"
                         + (f" (every table as {args.format}: tet-adaptive schema --format {args.format})"
                            if args.readme else ""))


def cmd_schema(args):
    apply_max_leaves(args)
    _check_combination(args)
    args.format = args.format or "text"
    if args.check:
        print(check_file(args.check, args.mesh))
        return 0
    if args.readme:
        sys.stdout.write(readme_section())
        return 0
    wanted = args.sections or list(SECTION_TITLES)
    unknown = [s for s in wanted if s not in SECTION_TITLES]
    if unknown:
        from ..errors import InputError
        raise InputError(f"schema: unknown section {unknown[0]!r} (sections: {', '.join(SECTION_TITLES)})")
    all_rows = sections()
    out = []
    if args.format == "json":
        import json
        out.append(json.dumps({name: json.loads(json_rows(all_rows[name])) for name in wanted}, indent=1))
    else:
        for name in wanted:
            table = markdown_table(all_rows[name]) if args.format == "markdown" else text_table(all_rows[name])
            head = f"## {SECTION_TITLES[name]}" if args.format == "markdown" else f"# {SECTION_TITLES[name]}"
            out.append(f"{head}\n\n{table}\n")
    sys.stdout.write("\n".join(out) + ("" if out[-1].endswith("\n") else "\n"))
    return 0


HELP = "print the schemas of scene files, the simulation block, node parameters and tree files; or --check a file"
