"""`kama bodies`: the body models and what each needs."""

from kama.bodies import BODIES


def add_parser(sub):
    p = sub.add_parser("bodies", help="list the body models and what each needs")
    p.set_defaults(func=run)


def run(args) -> int:
    for name, text in BODIES.items():
        print(f"{name:8s} {text}")
    return 0
