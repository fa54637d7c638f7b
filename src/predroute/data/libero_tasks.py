"""LIBERO's task order per suite, without the simulator (issue 16, item 5; paper Appendix B.1).

Official LIBERO files are named by task (`<task>_demo.hdf5`), and a folder lists them
alphabetically, which is not the benchmark's order (in `libero_object` task 1 is the cream cheese).
A file's task id is its task's position in the suite's list below: the order of
`libero.libero.benchmark.get_benchmark_dict()[suite]().get_task_names()` (task order index 0), which
a test checks against the installed package. LIBERO-PRO variants (`libero_object_lan`,
`libero_object_temp_x0.1`, ...) keep their base suite's tasks and order.
"""

from __future__ import annotations

from pathlib import Path

_OBJECT = ("alphabet_soup", "cream_cheese", "salad_dressing", "bbq_sauce", "ketchup", "tomato_sauce", "butter",
           "milk", "chocolate_pudding", "orange_juice")
_SPATIAL = ("between_the_plate_and_the_ramekin", "next_to_the_ramekin", "from_table_center", "on_the_cookie_box",
            "in_the_top_drawer_of_the_wooden_cabinet", "on_the_ramekin", "next_to_the_cookie_box", "on_the_stove",
            "next_to_the_plate", "on_the_wooden_cabinet")
TASK_ORDER: dict[str, tuple[str, ...]] = {
    "libero_spatial": tuple(f"pick_up_the_black_bowl_{s}_and_place_it_on_the_plate" for s in _SPATIAL),
    "libero_object": tuple(f"pick_up_the_{o}_and_place_it_in_the_basket" for o in _OBJECT),
    "libero_goal": (
        "open_the_middle_drawer_of_the_cabinet", "put_the_bowl_on_the_stove", "put_the_wine_bottle_on_top_of_the_cabinet",
        "open_the_top_drawer_and_put_the_bowl_inside", "put_the_bowl_on_top_of_the_cabinet",
        "push_the_plate_to_the_front_of_the_stove", "put_the_cream_cheese_in_the_bowl", "turn_on_the_stove",
        "put_the_bowl_on_the_plate", "put_the_wine_bottle_on_the_rack"),
    "libero_10": (
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
        "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
        "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
        "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
        "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
        "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
        "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
        "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
        "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it"),
}


def base_suite(suite: str) -> str | None:
    """The unperturbed suite a LIBERO-PRO suite derives from ('libero_object_temp_x0.1' -> 'libero_object')."""
    for base in sorted(TASK_ORDER, key=len, reverse=True):
        if suite == base or suite.startswith(base + "_"):
            return base
    return None


def task_stem(file_or_task: str) -> str:
    """'.../<task>_demo.hdf5', '<task>.bddl' or '<task>' -> '<task>'."""
    stem = Path(file_or_task).name
    for suffix in (".hdf5", ".h5", ".bddl"):
        stem = stem.removesuffix(suffix)
    return stem.removesuffix("_demo")


def official_task_id(suite: str, file_or_task: str) -> int | None:
    """The benchmark's id of a task (or of its official file) in `suite`, None when not one of its tasks."""
    names = TASK_ORDER.get(base_suite(suite) or "", ())
    stem = task_stem(file_or_task)
    return names.index(stem) if stem in names else None
