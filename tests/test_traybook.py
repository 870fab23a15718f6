"""The tray book: a restart resumes at the right cell and never sticks twice into one."""

import json

import pytest

from app.cell.traybook import EMPTY, PLANTED, UNKNOWN, TrayBook, TrayFull


def test_restart_in_mid_tray_resumes_without_double_sticking(tmp_path):
    p = tmp_path / "book.json"
    book = TrayBook.open(p, 32)
    for _ in range(5):
        c = book.reserve()
        book.finish(c, True, {"outcome": "planted"})
    on_the_way = book.reserve()  # the power goes while the arm carries this cutting
    del book
    again = TrayBook.open(p, 32)
    assert again.state[:5] == [PLANTED] * 5
    assert again.state[on_the_way] == UNKNOWN  # might hold a cutting: never stuck into again
    assert again.next_empty() == on_the_way + 1


def test_tray_full_waits_for_replacement(tmp_path):
    book = TrayBook.open(tmp_path / "b.json", 4)
    for _ in range(4):
        book.finish(book.reserve(), True, {})
    assert book.full
    with pytest.raises(TrayFull):
        book.reserve()
    book.replace_tray()
    assert book.tray_id == 2 and book.reserve() == 0


def test_a_missed_cutting_gives_its_cell_back(tmp_path):
    book = TrayBook.open(tmp_path / "b.json", 4)
    c = book.reserve()
    book.release(c)
    assert book.state[c] == EMPTY and book.reserve() == c


def test_every_change_is_on_disk_and_a_broken_book_is_refused(tmp_path):
    p = tmp_path / "b.json"
    book = TrayBook.open(p, 4)
    book.finish(book.reserve(), False, {"outcome": "depth"})
    assert json.loads(p.read_text())["cells"][0] == "failed"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="unreadable tray book"):
        TrayBook.open(p, 4)
    p.write_text(json.dumps({"tray_id": 1, "cells": ["empty"] * 3, "records": [{}] * 3}))
    with pytest.raises(ValueError, match="3 cells"):
        TrayBook.open(p, 4)
