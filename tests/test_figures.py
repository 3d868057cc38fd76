"""Figure styles: every curve of one figure is told apart by its colour and marker."""
from schedcp_cli.figures import STYLE, method_styles


def test_every_method_of_a_figure_has_its_own_colour_and_marker():
    names = [*STYLE, "schedcp_b100", "schedcp_wl_b100", "schedcp_u1_tf", "my_plugin"]
    styles = method_styles(names)
    assert set(styles) == set(names)
    looks = [(s.get("color"), s.get("marker"), s.get("ls", "-")) for s in styles.values()]
    assert len(set(looks)) == len(looks)
    assert styles["schedcp"] == STYLE["schedcp"]  # the paper's methods keep their fixed style
    assert method_styles(["my_plugin", "schedcp"])["my_plugin"] == styles["schedcp_b100"]  # by order, not by name
