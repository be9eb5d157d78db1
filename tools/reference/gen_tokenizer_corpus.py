#!/usr/bin/env python3
"""Qwen2 tokenizer parity corpus: tiktoken (on Python's NFC) vs HF tokenizers, for the Rust BPE tokenizer.

    python3 tools/reference/gen_qwen2_tokenizer.py --wheel dashscope-2.0.2-py3-none-any.whl   # first
    python3 tools/reference/gen_tokenizer_corpus.py --wheel dashscope-2.0.2-py3-none-any.whl
        # -> tests/fixtures/tokenizer/{corpus.jsonl.gz,README.md}

Needs `pip install tiktoken tokenizers`. The strings come from seeded generators (random.Random(SEED)) over
the categories in CATEGORIES: robot instructions, prose, CJK, Hangul (precomposed and conjoining jamo),
NFC compositions and reorderings, every canonical decomposition and every combining mark of Python's
Unicode database, numbers, whitespace, punctuation, emoji and other 4-byte characters, contractions
(incl. "'ſ"), added-token text, random mixes, long strings, random assigned code points.

For every string s (expected = tiktoken, the newer Unicode version wins):
  ids      tiktoken Encoding(PATTERN, qwen.tiktoken ranks).encode_ordinary(unicodedata.normalize("NFC", s));
           must equal HF tokenizers (presets/qwen2-tokenizer/tokenizer.json.gz with added_tokens emptied)
           .encode(s, add_special_tokens=False).ids, unless Python's NFC(s) != HF's normalize_str(s): then the
           line gets "nfc_differs_hf": true (HF's NFC tables are older than Python's).
  tiny     the same for presets/tiny/tokenizer.json (ranks 0..499), same rule.
  special  only where s or NFC(s) holds added-token text: tiktoken .encode(NFC(s), allowed_special="all") vs HF
           with the added tokens. HF matches added tokens on the raw text and normalizes the pieces between
           them; tiktoken (and this fixture) normalizes first. Where that order matters (">" + U+0338 composes
           to U+226F, eating the token's ">"), the line gets "special_split_first_differs": true, after
           checking that HF equals a tiktoken simulation of split-then-normalize.
Any other difference is an error (exit 1). tiktoken's decode_bytes(ids) == NFC(s).encode() is checked for
ids, tiny and special. Lines: {"text", "cat", "ids", "tiny"[, "special"][, "nfc_differs_hf"]
[, "special_split_first_differs", "special_split_first" (the ids in HF's order, which ftact follows:
added tokens matched in the raw text, as tokenizer.json's "normalized": false says, then Python's NFC of the
pieces between them)]}, json.dumps(ensure_ascii=True), gzip level 9, mtime 0.
"""
import argparse
import gzip
import hashlib
import json
import os
import random
import sys
import unicodedata

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gen_qwen2_tokenizer as q2  # noqa: E402

SEED = 20240611
ROOT = q2.ROOT
ADDED_TEXTS = [c for c, _, _ in q2.ADDED_TOKENS]

# ---------------------------------------------------------------------------------------------------------------
# word lists

VERBS = ["pick up", "grasp", "push", "pull", "lift", "place", "put", "move", "slide", "rotate", "flip", "stack",
         "open", "close", "wipe", "pour", "hand over", "drop", "insert", "press", "turn", "fold", "unfold", "hang",
         "sweep", "grab", "take", "nudge", "tilt", "shake", "squeeze", "release", "throw", "carry", "align"]
OBJECTS = ["block", "cube", "cup", "mug", "bowl", "bottle", "can", "spoon", "fork", "knife", "plate", "sponge",
           "towel", "lid", "drawer", "door", "button", "switch", "apple", "banana", "orange", "carrot", "marker",
           "pen", "toy car", "screwdriver", "wrench", "box", "basket", "cloth", "shirt", "sock", "lego brick",
           "tennis ball", "peg", "ring", "cable", "plug", "faucet", "microwave", "kettle", "egg", "tomato"]
COLORS = ["red", "green", "blue", "yellow", "orange", "purple", "pink", "black", "white", "gray", "grey", "brown",
          "light blue", "dark green", "transparent", "silver", "golden", "beige", "teal", "magenta"]
CONTAINERS = ["bowl", "basket", "box", "tray", "bin", "pot", "pan", "drawer", "cabinet", "sink", "shelf", "bag"]
SIDES = ["left", "right", "front", "back", "top", "bottom", "middle", "far", "near", "upper left", "lower right"]
PREPS = ["into", "onto", "next to", "behind", "in front of", "to the left of", "to the right of", "under", "above",
         "inside", "on top of", "beside", "near"]
ADVERBS = ["gently", "slowly", "quickly", "carefully", "firmly", "softly", "precisely", "", "", ""]
ROBOT_TEMPLATES = [
    "{verb} the {color} {obj}",
    "{verb} the {color} {obj} and place it {prep} the {color2} {cont}",
    "{verb} the {obj} on the {side} side of the table",
    "please {verb} the {color} {obj} {adv}",
    "move the {color} {obj} {n} cm to the {side}",
    "{verb} {k} {color} {obj}s and stack them {prep} the {cont}",
    "open the {side} drawer, then put the {obj} inside",
    "rotate the {obj} by {angle} degrees {adv}",
    "first {verb} the {obj}; then {verb2} the {color2} {obj2}",
    "can you {verb} the {color} {obj} {prep} the {cont}?",
    "{verb} the {obj} {prep} the {cont}, then return to home position",
    "Step {k}: {verb} the {color} {obj}.\nStep {k2}: {verb2} it {prep} the {cont}.",
    "the robot should {verb} the {color} {obj} with its {side} gripper",
    "{verb} the {color}-{obj} ({color2}) {prep} the {cont} #{n}",
    "don't {verb} the {obj}; it's {color}, not {color2}",
    "{verb} the {obj} to x={x}, y={y}, z={z}",
]
PROSE = [
    "The quick brown fox jumps over the lazy dog.",
    "Sphinx of black quartz, judge my vow!",
    "It was the best of times, it was the worst of times, it was the age of wisdom, it was the age of foolishness.",
    "In 1969, Neil Armstrong became the first person to walk on the Moon.",
    "\"Where are you going?\" she asked. \"Nowhere,\" he replied -- quietly.",
    "A robot may not injure a human being or, through inaction, allow a human being to come to harm.",
    "The mitochondria is the powerhouse of the cell; its membrane potential is about 150 mV.",
    "Dr. Smith's lab (room 4B) opens at 9:30 a.m. on weekdays -- except holidays.",
    "“Smart quotes” and ‘single ones’ are common in typeset text… aren’t they?",
    "Em dashes—like this—and en dashes (pages 10–20) are distinct from hyphens.",
    "She sells seashells by the seashore; the shells she sells are surely seashells.",
    "To be, or not to be, that is the question: whether 'tis nobler in the mind to suffer.",
    "E = mc^2, where c ≈ 3.00 × 10^8 m/s, and ħ = h / 2π.",
    "Temperatures ranged from -40°C to +45°C (−40°F to 113°F).",
    "The café served crème brûlée, jalapeño poppers, and a piña colada.",
    "Über-fast Straße traffic in Zürich and Köln rarely reaches São Paulo levels.",
    "Open the pod bay doors, HAL. I'm sorry, Dave. I'm afraid I can't do that.",
    "All work and no play makes Jack a dull boy.",
    "Visit https://example.com/path?query=1&lang=en#section or email info@example.org.",
    "Version 2.5.1-rc3 fixed bug #4521 (see CHANGELOG.md).",
    "Whoever fights monsters should see to it that in the process he does not become a monster.",
    "The U.S.A., U.K., and E.U. signed the treaty on 2023-11-05.",
    "I've been there; you'd've loved it; they'll never know; we're done.",
    "Mr. O'Brien's dog—a three-year-old Labrador—won't stop barking at 3 a.m.",
    "Lorem ipsum dolor sit amet, consectetur adipiscing elit, sed do eiusmod tempor incididunt ut labore.",
    "THE END?! No... not yet!!! (Maybe.)",
    "tabs\tseparate\tcolumns\tin\tTSV files",
    "Line one\nLine two\r\nLine three\rLine four",
]
CHINESE = [
    "把红色的方块放到蓝色的碗里。", "请拿起桌子左边的杯子。", "机器人正在打开抽屉，然后把勺子放进去。",
    "今天天气很好，我们去公园散步吧！", "人工智能正在改变世界。", "你好，世界！", "把苹果和香蕉放在盘子上，谢谢。",
    "他说：“我明天再来。”", "第一步：抓取瓶子；第二步：倒水。", "这是一个测试句子，包含数字123和English单词。",
    "中华人民共和国成立于1949年10月1日。", "请小心轻放易碎物品", "机械臂向右移动五厘米", "繁體中文：請把門關上。",
    "龍、鳳、龜、麟", "《红楼梦》是中国古典小说。",
]
CJK_CHARS = "的一是不了人我在有他这为之大来以个中上们到说国和地也子时道出而要于就下得可你年生自会那后能对着事其里所去行过家十用发天如然作方成者多日都三小军二无同么经法当起与好看学进种将还分此心前面又定见只主没公从红蓝绿黄杯碗盘勺瓶盒抽屉左右拿放推拉"
JAPANESE = [
    "赤いブロックを青いボウルに入れてください。", "こんにちは、世界！", "ロボットが引き出しを開けます。",
    "東京は日本の首都です。", "カタカナとひらがなと漢字が混ざっています。", "ｶﾀｶﾅ ﾊﾝｶｸ", "ありがとうございました。",
    "左側のカップを持ち上げて、右に置いてください。", "私はコーヒーが好きです☕", "ゔぁいおりん、ヴァイオリン",
    "「こんにちは」と彼女は言った。", "昨日は雨でしたが、今日は晴れです。",
]
KANA = "あいうえおかきくけこさしすせそたちつてとなにぬねのはひふへほまみむめもやゆよらりるれろわをんがぎぐげござじずぜぞだぢづでどばびぶべぼぱぴぷぺぽアイウエオカキクケコサシスセソタチツテトナニヌネノハヒフヘホマミムメモヤユヨラリルレロワヲンガギグゲゴパピプペポーッャュョ"
KOREAN = [
    "빨간 블록을 파란 그릇에 넣어 주세요.", "안녕하세요, 세계!", "로봇이 서랍을 엽니다.", "대한민국의 수도는 서울입니다.",
    "왼쪽 컵을 들어서 오른쪽에 놓으세요.", "감사합니다!", "한국어 텍스트와 English 단어 123",
]
ACCENTED_WORDS = ["café", "naïve", "Ångström", "résumé", "Việt Nam", "Đà Nẵng", "Zürich", "São Paulo", "Kraków",
                  "Åland", "Ørsted", "Œuvre", "façade", "jalapeño", "Ελληνικά", "ᾅδης", "Йошкар-Ола", "ёлка",
                  "Ḥaḍramawt", "Nguyễn Thị Minh Khai", "Tiếng Việt có dấu", "Ǆemal", "ǅ", "ḱ", "Ṩ", "ǖǘǚǜ",
                  "Čeština", "Şişli", "Łódź", "ﬁne", "Ωmega", "Kelvin", "Å", "x̧ỵ̈"]
MARKS = ["\u0300", "\u0301", "\u0302", "\u0303", "\u0304", "\u0306", "\u0307", "\u0308", "\u030A", "\u030B",
         "\u030C", "\u0323", "\u0324", "\u0327", "\u0328", "\u0331", "\u0345", "\u031B", "\u0334", "\u0338",
         "\u0313", "\u0342", "\u0653", "\u05B0", "\u093C", "\u3099", "\u302A"]
NEW_MARK_RANGES = [(0x1AB0, 0x1ACE), (0x1DF6, 0x1DFF), (0x10D24, 0x10D27), (0x10EAB, 0x10EAC), (0x10F46, 0x10F50),
                   (0x10F82, 0x10F85), (0x16FF0, 0x16FF1), (0x1E944, 0x1E94A), (0x1E130, 0x1E136),
                   (0x1E2EC, 0x1E2EF), (0x11D42, 0x11D45), (0x0898, 0x089F), (0x08CA, 0x08E1)]
WS_PIECES = [" ", "  ", "\t", "\n", "\r\n", "\r", "\u00a0", "\u3000", "\u2028", "\u2029", "\u000b", "\u000c",
             "\u0085", "\u2003", "\u2009", "\u202f", "\u200b", "\ufeff", " \n", "\n\n", "\t\t", "\r\n\r\n"]
PUNCT = list("!\"#$%&'()*+,-./:;<=>?@[\\]^_`{|}~") + ["…", "—", "–", "«", "»", "“", "”", "‘", "’", "·", "•", "§",
                                                      "¶", "†", "‡", "※", "、", "。", "！", "？", "，", "：", "¿", "¡"]
CODE_SNIPPETS = [
    "fn main() {\n    println!(\"Hello, world!\");\n}\n",
    "def f(x):\n\treturn x**2 + 1  # square\n",
    "{\"name\": \"pick\", \"arguments\": {\"object\": \"red_block\", \"force\": 0.5}}",
    "if (a && b || !c) { x += y >> 2; } else { x -= *p; }",
    "<div class=\"row\"><span id='x'>text</span></div>",
    "SELECT * FROM robots WHERE status = 'idle' AND battery > 0.25;",
    "## Heading\n\n- item 1\n- item 2\n\n```python\nprint('hi')\n```\n",
    "a := []int{1, 2, 3}; for _, v := range a { fmt.Println(v) }",
    "$ cargo test --release -- --nocapture 2>&1 | tee log.txt",
    "x = y[i:j:k] @ W.T  # (batch, seq, dim)",
]
EMOJI = ["😀", "👍", "👍🏽", "👍🏿", "👨‍👩‍👧‍👦", "🏳️‍🌈", "🏴‍☠️", "🇺🇸", "🇨🇳", "🇯🇵", "🇩🇪🇫🇷", "1️⃣", "#️⃣", "❤️",
         "❤", "🧑🏿‍🚀", "👩🏻‍💻", "🤖", "🦾", "🦿", "🔴", "🟦", "✅", "❌", "⚠️", "🎉🎉🎉", "😂🤣", "🫠", "🫶🏼", "☕",
         "🏴\U000E0067\U000E0062\U000E0073\U000E0063\U000E0074\U000E007F", "👁️‍🗨️", "🧔‍♀️", "©️", "™"]
FOUR_BYTE = ["𝐀𝐁𝐂", "𝑥 + 𝑦 = 𝑧", "𝔸𝔹ℂ", "𝟙𝟚𝟛", "𝟎𝟏", "𠀀", "𠮷野家", "𡈽", "𪚥", "𐌰𐌱𐌲", "𝄞", "𐀀𐀁",
             "𓀀𓀁", "🀄", "𝒜𝒷𝒸", "𝕏", "𞤀𞤢", "𐐀𐐨", "𑀓𑀼", "\U00020BB7", "\U0002A6D6", "\U000F0000", "\U0010FFFD"]
CONTRACTION_SUFFIX = ["s", "t", "re", "ve", "m", "ll", "d"]
CONTRACTION_WORDS = ["it", "don", "we", "they", "I", "you", "he", "she", "that", "what", "can", "won", "O", "rock",
                     "Jack", "robot", "there", "who", "y", ""]

CATEGORIES = ["robot", "prose", "chinese", "japanese", "korean", "jamo", "accents", "reorder", "decompositions",
              "ccc_marks", "new_marks", "numbers", "whitespace", "punctuation", "code", "emoji", "four_byte",
              "contractions", "added_tokens", "mixed", "long", "random_bmp", "random_supp"]


def recase(rng, s):
    k = rng.randrange(6)
    if k == 0:
        return s.upper()
    if k == 1:
        return s.title()
    if k == 2:
        return s[:1].upper() + s[1:]
    if k == 3:
        return "".join(c.upper() if rng.random() < 0.3 else c for c in s)
    return s


def gen_robot(rng, n):
    out = []
    for _ in range(n):
        t = rng.choice(ROBOT_TEMPLATES)
        s = t.format(verb=rng.choice(VERBS), verb2=rng.choice(VERBS), obj=rng.choice(OBJECTS),
                     obj2=rng.choice(OBJECTS), color=rng.choice(COLORS), color2=rng.choice(COLORS),
                     cont=rng.choice(CONTAINERS), side=rng.choice(SIDES), prep=rng.choice(PREPS),
                     adv=rng.choice(ADVERBS), n=rng.randint(1, 60), k=rng.randint(1, 9), k2=rng.randint(2, 12),
                     angle=rng.choice([15, 30, 45, 90, 180, 270, -90, 22.5]),
                     x=round(rng.uniform(-1, 1), rng.randint(0, 4)), y=round(rng.uniform(-1, 1), 3),
                     z=rng.randint(0, 500))
        s = s.replace("  ", " ").strip() if rng.random() < 0.8 else s
        s = recase(rng, s)
        s += rng.choice(["", "", ".", "!", "?", "...", " .", ";", ",", "!!", " please", ".\n", "\n"])
        r = rng.random()
        if r < 0.08:
            s = " " + s
        elif r < 0.12:
            s = s + "  "
        elif r < 0.15:
            s = s.replace(" ", "  ")
        elif r < 0.18:
            s = s.replace(" ", "\t", 1)
        out.append(s)
    return out


def gen_prose(rng, n):
    out = list(PROSE)
    while len(out) < n:
        k = rng.randint(2, 5)
        sep = rng.choice([" ", " ", "\n", "\n\n", "  ", "\r\n"])
        out.append(sep.join(rng.choice(PROSE) for _ in range(k)))
    return out


def gen_cjk(rng, sentences, chars, n, extra=""):
    out = list(sentences)
    while len(out) < n:
        r = rng.random()
        if r < 0.5:
            out.append("".join(rng.choice(chars) for _ in range(rng.randint(1, 30))))
        elif r < 0.8:
            out.append(rng.choice(sentences) + rng.choice(["", " ", "\n", "。", "！"]) + rng.choice(sentences))
        else:
            out.append(rng.choice(sentences) + " " + rng.choice(OBJECTS) + " " + str(rng.randint(0, 9999)) + extra)
    return out


def gen_korean(rng, n):
    out = list(KOREAN)
    while len(out) < n:
        k = rng.randint(1, 20)
        s = "".join(chr(rng.randint(0xAC00, 0xD7A3)) for _ in range(k))
        if rng.random() < 0.4:
            s = rng.choice(KOREAN) + " " + s
        out.append(s)
    return out


def gen_jamo(rng, n):
    out = [unicodedata.normalize("NFD", s) for s in KOREAN]
    out += ["\u1100\u1161", "\u1100\u1161\u11a8", "\u1112\u1175\u11c2", "\u1100\u1161\u11a7", "\u1113\u1161",
            "\u1100\u1176", "\ua960\u1161", "\u1100\ud7b0", "\u3131\u314f", "\u1100", "\u1161", "\u11a8",
            "\uac00\u11a8", "\uac01\u11a8", "\u1100\u1100\u1161\u1161\u11a8\u11a8"]
    while len(out) < n:
        parts = []
        for _ in range(rng.randint(1, 8)):
            r = rng.random()
            if r < 0.4:  # decomposed modern syllable (composes under NFC)
                parts.append(unicodedata.normalize("NFD", chr(rng.randint(0xAC00, 0xD7A3))))
            elif r < 0.6:  # LV + T built by hand, sometimes with an out-of-range T (U+11A7 does not compose)
                parts.append(chr(rng.randint(0x1100, 0x1112)) + chr(rng.randint(0x1161, 0x1175))
                             + chr(rng.randint(0x11A7, 0x11C2)))
            elif r < 0.7:  # precomposed LV syllable + trailing jamo
                parts.append(chr(0xAC00 + 28 * rng.randrange(399)) + chr(rng.randint(0x11A8, 0x11C2)))
            elif r < 0.8:  # archaic / extended jamo: no composition
                parts.append(chr(rng.randint(0x1113, 0x115F)) + chr(rng.randint(0x1176, 0x11A7)))
            elif r < 0.9:
                parts.append(chr(rng.randint(0xA960, 0xA97C)) + chr(rng.randint(0xD7B0, 0xD7C6)))
            else:
                parts.append(chr(rng.randint(0x3131, 0x318E)))
        out.append(rng.choice(["", " "]).join(parts))
    return out


def gen_accents(rng, n):
    out = []
    for w in ACCENTED_WORDS:
        out += [w, unicodedata.normalize("NFD", w), unicodedata.normalize("NFKD", w)]
    out += ["e\u0301", "E\u0301", "A\u030a", "a\u030a", "A\u030a\u0301", "\u212b", "\u212a", "\u2126", "\u037e",
            "\u0387", "\u0340\u0341", "\u0344", "\u1fee", "\u0f73", "\u0958", "\u2adc", "\ufb1d", "\U0001d15e",
            "\u00c5\u0301", "\u03c9\u0345\u0313\u0301", "\u0391\u0313\u0301\u0345", "<\u0338", "=\u0338", ">\u0338"]
    while len(out) < n:
        base = rng.choice("aeiouAEIOUcnsyzgkqxwωαιυОиу")
        marks = [rng.choice(MARKS) for _ in range(rng.randint(1, 4))]
        s = base + "".join(marks)
        if rng.random() < 0.4:
            s = rng.choice(OBJECTS) + " " + s + rng.choice(["", "s", " it", "."])
        out.append(s)
    return out


def gen_reorder(rng, n):
    out = ["a\u0323\u0302", "a\u0302\u0323", "\u1ea1\u0302", "\u00e2\u0323", "o\u031b\u0301", "o\u0301\u031b",
           "u\u0308\u0304", "u\u0304\u0308", "q\u0307\u0323", "q\u0323\u0307", "\u1e0b\u0323", "\u1e0d\u0307",
           "e\u0327\u0306", "e\u0306\u0327", "a\u0345\u0301", "\u03b1\u0345\u0301\u0313",
           "x\u0301\u0334\u0323\u031b\u0345", "\u05d1\u05bc\u05b0", "\u05d1\u05b0\u05bc"]
    while len(out) < n:
        base = rng.choice("aeoudqxAEOUDQXαωи")
        ms = [rng.choice(MARKS) for _ in range(rng.randint(2, 6))]
        rng.shuffle(ms)
        out.append(base + "".join(ms) + rng.choice(["", " ", "b", "\u0301"]))
    return out


def all_codepoints():
    return [c for c in range(0x110000) if not 0xD800 <= c <= 0xDFFF]


def gen_decompositions():
    """NFD of every character with a canonical decomposition (Hangul syllables aside), four per string."""
    cps = [c for c in all_codepoints() if not 0xAC00 <= c <= 0xD7A3 and unicodedata.decomposition(chr(c))
           and not unicodedata.decomposition(chr(c)).startswith("<")]
    out = []
    for i in range(0, len(cps), 4):
        out.append(" ".join(unicodedata.normalize("NFD", chr(c)) for c in cps[i:i + 4]))
    # compositions whose parts come apart (NFD) and go back: Kaithi, Chakma, Grantha, Tirhuta, Siddham, Dives Akuru
    out += ["\U00011099\U000110ba", "\U00011131\U00011127", "\U00011347\U0001133e", "\U000114b9\U000114ba",
            "\U000115b8\U000115af", "\U00011935\U00011930", "\U00011935\U0001193b\U00011930"]
    return out


def gen_ccc_marks():
    """Every combining mark of Python's Unicode data in a sequence NFC must reorder."""
    out = []
    for c in all_codepoints():
        cc = unicodedata.combining(chr(c))
        if cc == 0:
            continue
        if cc > 1:
            out.append("q" + chr(c) + "\u0334")      # U+0334 has ccc 1: NFC puts it first
        else:
            out.append("q\u0301" + chr(c))            # ccc 1 mark after U+0301 (230): NFC swaps them
    return out


def gen_new_marks(rng, n):
    marks = [chr(c) for a, b in NEW_MARK_RANGES for c in range(a, b + 1)
             if unicodedata.category(chr(c)) != "Cn" and unicodedata.combining(chr(c))]
    out = []
    while len(out) < n:
        ms = [rng.choice(marks) for _ in range(rng.randint(1, 3))] + [rng.choice(MARKS) for _ in range(rng.randint(0, 2))]
        rng.shuffle(ms)
        base = rng.choice(["a", "e", "q", "x", "\u0628", "\U00010d00", "\U00010f30", "\U0001e900", "o"])
        s = base + "".join(ms)
        if rng.random() < 0.3:
            s = "word " + s + " end"
        out.append(s)
    return out


def digits(rng, k, alphabet="0123456789"):
    return "".join(rng.choice(alphabet) for _ in range(k))


def gen_numbers(rng, n):
    arabic_indic, ext_arabic = "٠١٢٣٤٥٦٧٨٩", "۰۱۲۳۴۵۶۷۸۹"
    fullwidth, devanagari = "０１２３４５６７８９", "०१२३४५६७८९"
    out = ["0", "00", "007", "1234567890", "3.14159", "1,234,567.89", "1 234 567", "1\u00a0234", "1\u202f234",
           "-42", "+1e-10", "6.02e23", "0x1F", "0b1011", "12.5cm", "50%", "$19.99", "€1.000,50", "2024-06-01T12:30:00Z",
           "192.168.0.1", "+1 (555) 123-4567", "²³¹", "½ ¼ ¾", "Ⅻ ⅻ", "① ② ⑳", "٣.١٤", "١٢٣٤٥", "１２３", "४२",
           "𝟙𝟚𝟛", "v1.2.3", "1st 2nd 3rd 4th", "10:30", "3/4", "1e100", "９９．９％"]
    while len(out) < n:
        r = rng.random()
        k = rng.randint(1, 40)
        if r < 0.3:
            s = digits(rng, k)
        elif r < 0.45:
            s = digits(rng, rng.randint(1, 12)) + "." + digits(rng, rng.randint(1, 12))
        elif r < 0.55:
            v = rng.randint(1000, 10 ** rng.randint(4, 18))
            s = f"{v:,}"
            if rng.random() < 0.3:
                s = s.replace(",", rng.choice([".", " ", "\u00a0", "'", "\u202f"]))
        elif r < 0.62:
            s = digits(rng, k, rng.choice([arabic_indic, ext_arabic, fullwidth, devanagari]))
        elif r < 0.7:
            s = "".join(rng.choice("0123456789" + arabic_indic + fullwidth) for _ in range(k))
        elif r < 0.8:
            s = rng.choice(OBJECTS) + " " + digits(rng, rng.randint(1, 6)) + rng.choice(["", "mm", " cm", "kg", "%"])
        elif r < 0.9:
            s = " ".join(digits(rng, rng.randint(1, 5)) for _ in range(rng.randint(2, 6)))
        else:
            s = rng.choice(["x", "-", "+", "(", "#", "No."]) + digits(rng, k) + rng.choice(["", ")", ".", "\n"])
        out.append(s)
    return out


def gen_whitespace(rng, n):
    out = [" ", "  ", "\t", "\n", "\r\n", "\r", "\u00a0", "\u3000", "\u2028", " \n ", "\n \n", "a \n b", " a", "a ",
           "  a  ", "\ta\t", "\n\na", "a\n\n", "a\r\n\r\nb", " \u00a0 ", "\u3000a\u3000", "a\u2028b", "a\u2029b",
           "a\u0085b", "a\u000bb\u000cc", "hello   world", "hello \t world", "x\u200by", "\ufeffBOM"]
    while len(out) < n:
        parts = []
        for _ in range(rng.randint(1, 6)):
            if rng.random() < 0.5:
                parts.append("".join(rng.choice(WS_PIECES) for _ in range(rng.randint(1, 5))))
            else:
                parts.append(rng.choice(["word", "a", "pick", "红", "x1", ".", "é", "🤖", "Hello", "'s"]))
        out.append("".join(parts))
    return out


def gen_punct(rng, n):
    out = ["...", "!!!", "?!", "--", "---", "***", "///", "''", "\"\"", "()", "[]{}", "<>", "<<>>", "|", "||", "a.b",
           "a,b", "a;b", "!!!\n\n", "...\r\n", " ...\n\n\n", "e.g.", "i.e.,", "(see above)", "[1][2]", "<|", "|>",
           "<||>", "<|im", "im_start|>"]
    while len(out) < n:
        parts = []
        for _ in range(rng.randint(1, 5)):
            if rng.random() < 0.6:
                parts.append("".join(rng.choice(PUNCT) for _ in range(rng.randint(1, 6))))
            else:
                parts.append(rng.choice(["word", " ", "\n", "\r\n", "x", "9", " the", "好"]))
        out.append("".join(parts))
    return out


def gen_code(rng, n):
    out = list(CODE_SNIPPETS)
    while len(out) < n:
        out.append("".join(rng.choice(CODE_SNIPPETS) for _ in range(rng.randint(1, 3))))
    return out


def gen_emoji(rng, n):
    out = list(EMOJI)
    while len(out) < n:
        k = rng.randint(1, 6)
        s = rng.choice(["", " "]).join(rng.choice(EMOJI) for _ in range(k))
        if rng.random() < 0.5:
            s = rng.choice(["pick the", "I love", "robot", "好", "done", ""]) + rng.choice([" ", ""]) + s
        out.append(s)
    return out


def gen_four_byte(rng, n):
    out = list(FOUR_BYTE)
    while len(out) < n:
        r = rng.random()
        if r < 0.4:
            s = "".join(rng.choice(FOUR_BYTE) for _ in range(rng.randint(1, 4)))
        elif r < 0.7:
            s = "".join(chr(rng.randint(0x1D400, 0x1D7FF)) for _ in range(rng.randint(1, 8)))
        else:
            s = "".join(chr(rng.randint(0x20000, 0x2A6DF)) for _ in range(rng.randint(1, 8)))
        s = "".join(c for c in s if unicodedata.category(c) != "Cn")
        if s:
            out.append(s + rng.choice(["", " ", " x", "1"]))
    return out


def gen_contractions(rng, n):
    out = ["it's", "IT'S", "don't", "DON'T", "we're", "WE'RE", "We'Re", "they've", "THEY'VE", "They'Ve", "I'm", "I'M",
           "you'll", "YOU'LL", "You'Ll", "he'd", "HE'D", "'s", "'S", "'t", "'T", "'re", "'Re", "'RE", "'rE", "'ve",
           "'VE", "'vE", "'m", "'M", "'ll", "'LL", "'lL", "'Ll", "'d", "'D", "'ſ", "it'ſ", "'ſt", "IT'ſ", "'ſſ",
           "''s", "'s's", "' s", "'S'", "’s", "'x", "'re'", "'ll'", "rock'n'roll", "O'Neil", "'dd", "'mm", "'ss",
           "'sS", "'T's", "'\u212a", "'\u017f\u0301", "'s\u0301", "'\u0073\u0323", " 's", "\n's", "'''", "x'", "'",
           "'1", "'é", "'ve'd", "y'all'd've"]
    suffixes = CONTRACTION_SUFFIX + ["ſ", "ſt", "x", "S", "T", "Re", "VE", "Ll", "D", "M"]
    while len(out) < n:
        sfx = rng.choice(suffixes)
        sfx = "".join(c.upper() if rng.random() < 0.5 else c for c in sfx)
        w = rng.choice(CONTRACTION_WORDS)
        s = w + "'" + sfx + rng.choice(["", "", " ", "s", "x", ".", "'", " it", "\n", "'s"])
        if rng.random() < 0.3:
            s = rng.choice(["Well, ", "oh ", "THE ", "", "1"]) + s + rng.choice([" go", " 's", "'d"])
        out.append(s)
    return out


def gen_added(rng, n):
    chat = ("<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n"
            "<|vision_start|><|image_pad|><|vision_end|>{instr}<|im_end|>\n<|im_start|>assistant\n")
    out = [t for t in ADDED_TEXTS]
    out += [chat.format(instr="pick up the red block"), chat.format(instr="把红色的方块放到蓝色的碗里。"),
            "<|im_end|><|im_end|>", "<<|im_start|>>", "<|im_start", "<|im_start|", "|im_start|>", "<|IM_START|>",
            " <|im_end|> ", "<|endoftext|><|endoftext|><|endoftext|>", "<tool_call>\n{\"name\": \"grasp\"}\n</tool_call>",
            "<tool_call></tool_call>", "< tool_call>", "<tool_call >", "</tool_call><tool_call>", "x<|im_end|>y",
            "'s<|im_end|>'s", "<|im_end|>\u0301", "<|im_end|>\u0338", "<tool_call>\u0338</tool_call>",
            "\u226e|im_start|>", "<|fim_prefix|>def f():<|fim_suffix|>\n<|fim_middle|>", "<|repo_name|>ftact<|file_sep|>src/lib.rs",
            "<|object_ref_start|>the red cup<|object_ref_end|><|box_start|>(10,20),(30,40)<|box_end|>",
            "<|quad_start|>1 2 3 4<|quad_end|>", "<|video_pad|>" * 5, "<|vision_pad|> <|vision_pad|>"]
    fillers = ["pick up the cup", " ", "\n", "你好", "'s", "123", "🤖", "e\u0301", "  ", "", "<", ">", "|", "<|", "|>"]
    while len(out) < n:
        parts = []
        for _ in range(rng.randint(2, 7)):
            if rng.random() < 0.45:
                parts.append(rng.choice(ADDED_TEXTS))
            else:
                parts.append(rng.choice(fillers))
        out.append("".join(parts))
    return out


def gen_random(rng, pool, n, lo, hi):
    return ["".join(rng.choice(pool) for _ in range(rng.randint(lo, hi))) for _ in range(n)]


def gen_mixed(rng, pools, n):
    names = [k for k in pools if k not in ("long", "decompositions", "ccc_marks")]
    out = []
    while len(out) < n:
        parts = [rng.choice(pools[rng.choice(names)]) for _ in range(rng.randint(2, 6))]
        parts = [p[:rng.randint(1, 60)] if rng.random() < 0.5 else p for p in parts]
        out.append(rng.choice(["", " ", "\n", "  ", "\t", ""]).join(parts))
    return out


def gen_long(rng):
    words = " ".join(rng.choice(PROSE) for _ in range(40))
    return [
        "a" * 3000,
        "a" * 4097,
        "ab" * 1500,
        "1234567890" * 300,
        digits(rng, 2500),
        " " * 3000,
        " " * 2999 + "x",
        "\n" * 2000,
        " \t" * 1000,
        "\r\n" * 800,
        "".join(rng.choice(CJK_CHARS) for _ in range(2000)),
        "".join(rng.choice(EMOJI) for _ in range(400)),
        words[:5000],
        "!" * 3000,
        "e\u0301" * 1000,
        ("pick up the red block " * 150).strip(),
    ]


def build_corpus():
    rng = random.Random(SEED)
    cps = all_codepoints()
    bmp = [chr(c) for c in cps if c < 0x10000 and unicodedata.category(chr(c)) != "Cn"]
    supp = [chr(c) for c in cps if c >= 0x10000 and unicodedata.category(chr(c)) != "Cn"]
    pools = {}
    pools["robot"] = gen_robot(rng, 1500)
    pools["prose"] = gen_prose(rng, 350)
    pools["chinese"] = gen_cjk(rng, CHINESE, CJK_CHARS, 250)
    pools["japanese"] = gen_cjk(rng, JAPANESE, KANA + CJK_CHARS[:60], 220, extra="です")
    pools["korean"] = gen_korean(rng, 200)
    pools["jamo"] = gen_jamo(rng, 200)
    pools["accents"] = gen_accents(rng, 300)
    pools["reorder"] = gen_reorder(rng, 200)
    pools["decompositions"] = gen_decompositions()
    pools["ccc_marks"] = gen_ccc_marks()
    pools["new_marks"] = gen_new_marks(rng, 150)
    pools["numbers"] = gen_numbers(rng, 400)
    pools["whitespace"] = gen_whitespace(rng, 350)
    pools["punctuation"] = gen_punct(rng, 250)
    pools["code"] = gen_code(rng, 60)
    pools["emoji"] = gen_emoji(rng, 200)
    pools["four_byte"] = gen_four_byte(rng, 150)
    pools["contractions"] = gen_contractions(rng, 300)
    pools["added_tokens"] = gen_added(rng, 300)
    pools["random_bmp"] = gen_random(rng, bmp, 400, 1, 24)
    pools["random_supp"] = gen_random(rng, supp, 300, 1, 16)
    pools["long"] = gen_long(rng)
    pools["mixed"] = gen_mixed(rng, pools, 600)
    corpus = {}
    for cat in CATEGORIES:
        for s in pools[cat]:
            assert not any(0xD800 <= ord(c) <= 0xDFFF for c in s)
            if s and s not in corpus:
                corpus[s] = cat
    return list(corpus.items())


# ---------------------------------------------------------------------------------------------------------------


def esc(s, limit=48):
    cps = [f"U+{ord(c):04X}" for c in s]
    return " ".join(cps[:limit]) + (f" … ({len(cps)} code points)" if len(cps) > limit else "")


def hf_tokenizer(text, keep_added):
    import tokenizers
    obj = json.loads(text)
    if not keep_added:
        obj["added_tokens"] = []
    return tokenizers.Tokenizer.from_str(json.dumps(obj, ensure_ascii=False))


def split_first_simulation(enc, s):
    """HF's order with tiktoken: split raw s on added-token text (leftmost, longest), NFC + encode the pieces."""
    special = {c: tid for c, tid, _ in q2.ADDED_TOKENS}
    ids, i, run = [], 0, []
    while i < len(s):
        hit = None
        for t in ADDED_TEXTS:
            if s.startswith(t, i) and (hit is None or len(t) > len(hit)):
                hit = t
        if hit is None:
            run.append(s[i])
            i += 1
            continue
        ids += enc.encode_ordinary(unicodedata.normalize("NFC", "".join(run)))
        run = []
        ids.append(special[hit])
        i += len(hit)
    ids += enc.encode_ordinary(unicodedata.normalize("NFC", "".join(run)))
    return ids


def main():
    import tiktoken
    import tokenizers

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    q2.add_source_args(ap)
    ap.add_argument("--full", default=os.path.join(ROOT, "presets", "qwen2-tokenizer", "tokenizer.json.gz"))
    ap.add_argument("--tiny", default=os.path.join(ROOT, "presets", "tiny", "tokenizer.json"))
    ap.add_argument("--out", default=os.path.join(ROOT, "tests", "fixtures", "tokenizer"))
    args = ap.parse_args()

    ranks = q2.load_ranks(args.tiktoken, args.wheel)
    tiny_ranks = q2.tiny_ranks(ranks)
    specials = {c: i for c, i, _ in q2.ADDED_TOKENS}
    enc = tiktoken.Encoding(name="qwen2", pat_str=q2.PATTERN, mergeable_ranks=ranks, special_tokens=specials)
    enc_tiny = tiktoken.Encoding(name="qwen2_tiny", pat_str=q2.PATTERN, mergeable_ranks=tiny_ranks, special_tokens={})
    with gzip.open(args.full, "rt", encoding="utf-8") as f:
        full_text = f.read()
    with open(args.tiny, encoding="utf-8") as f:
        tiny_text = f.read()
    hf = hf_tokenizer(full_text, keep_added=False)
    hf_sp = hf_tokenizer(full_text, keep_added=True)
    hf_tiny = hf_tokenizer(tiny_text, keep_added=False)

    corpus = build_corpus()
    texts = [s for s, _ in corpus]
    print(f"{len(texts)} strings")
    hf_ids = [e.ids for e in hf.encode_batch(texts, add_special_tokens=False)]
    hf_tiny_ids = [e.ids for e in hf_tiny.encode_batch(texts, add_special_tokens=False)]
    sp_idx = [i for i, s in enumerate(texts)
              if any(t in s or t in unicodedata.normalize("NFC", s) for t in ADDED_TEXTS)]
    hf_sp_ids = dict(zip(sp_idx, (e.ids for e in hf_sp.encode_batch([texts[i] for i in sp_idx],
                                                                     add_special_tokens=False))))

    lines, errors, nfc_diff, split_diff = [], [], [], []
    stats = {c: [0, 0, 0] for c in CATEGORIES}  # strings, code points, ids
    for i, (s, cat) in enumerate(corpus):
        nfc = unicodedata.normalize("NFC", s)
        hf_nfc = hf.normalizer.normalize_str(s)
        ids = enc.encode_ordinary(nfc)
        tiny = enc_tiny.encode_ordinary(nfc)
        rec = {"text": s, "cat": cat, "ids": ids, "tiny": tiny}
        if enc.decode_bytes(ids) != nfc.encode() or enc_tiny.decode_bytes(tiny) != nfc.encode():
            errors.append(f"decode_bytes mismatch: {esc(s)}")
        differs = nfc != hf_nfc
        for name, a, b in (("ids", ids, hf_ids[i]), ("tiny", tiny, hf_tiny_ids[i])):
            if a != b and not differs:
                errors.append(f"{name}: tiktoken != HF with equal NFC [{cat}] {esc(s)}\n  tiktoken {a[:40]}\n  hf       {b[:40]}")
        if i in hf_sp_ids:
            sp = enc.encode(nfc, allowed_special="all")
            rec["special"] = sp
            if enc.decode_bytes(sp) != nfc.encode():
                errors.append(f"special decode_bytes mismatch: {esc(s)}")
            b = hf_sp_ids[i]
            sf = split_first_simulation(enc, s)
            if sf != sp:
                # the order matters here: ftact follows HF's (added tokens in the raw text, then NFC
                # of the pieces between them), with Python's NFC
                rec["special_split_first_differs"] = True
                rec["special_split_first"] = sf
                split_diff.append((s, sp, sf))
            if sf != b and not differs:
                errors.append(f"special: split-first tiktoken != HF [{cat}] {esc(s)}\n  tiktoken {sf[:40]}\n  hf       {b[:40]}")
        if differs:
            rec["nfc_differs_hf"] = True
            nfc_diff.append((s, cat, nfc, hf_nfc, ids == hf_ids[i]))
        st = stats[cat]
        st[0] += 1
        st[1] += len(s)
        st[2] += len(ids)
        lines.append(json.dumps(rec, ensure_ascii=True))
    if errors:
        print(f"{len(errors)} errors:")
        for e in errors[:50]:
            print(e)
        sys.exit(1)

    data = ("\n".join(lines) + "\n").encode("ascii")
    gz = q2.gzip_bytes(data)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "corpus.jsonl.gz")
    with open(path, "wb") as f:
        f.write(gz)
    print(f"wrote {os.path.relpath(path, ROOT)} ({len(gz)} bytes gz, {len(data)} bytes jsonl, "
          f"sha256 {hashlib.sha256(gz).hexdigest()[:16]})")
    n_sp = sum(1 for i in hf_sp_ids)
    readme = make_readme(stats, len(corpus), n_sp, nfc_diff, split_diff, tiktoken.__version__,
                         tokenizers.__version__)
    rpath = os.path.join(args.out, "README.md")
    with open(rpath, "w", encoding="utf-8") as f:
        f.write(readme)
    print(f"wrote {os.path.relpath(rpath, ROOT)} ({len(readme.encode())} bytes)")
    print(f"summary: {len(corpus)} strings, {sum(v[2] for v in stats.values())} ids, {n_sp} with special, "
          f"{len(nfc_diff)} HF/Python NFC disagreements ({sum(1 for d in nfc_diff if not d[4])} change the ids), "
          f"{len(split_diff)} special-split-order differences, 0 other differences")


def make_readme(stats, n, n_sp, nfc_diff, split_diff, tk_ver, hf_ver):
    out = []
    w = out.append
    w("# Qwen2 tokenizer parity corpus\n")
    w("`corpus.jsonl.gz`: one JSON object per line (ASCII, `json.dumps(ensure_ascii=True)`; gzip level 9, mtime 0):\n")
    w("- `text`: the input string (not normalized); `cat`: its generator category (below);")
    w("- `ids`: Qwen2 token ids of `unicodedata.normalize(\"NFC\", text)` with added-token text treated as ordinary text")
    w("  (tiktoken `encode_ordinary` with qwen.tiktoken and Qwen2's split regex);")
    w("- `tiny`: the same with the `tiny` preset's vocabulary (ranks 0..499, `presets/tiny/tokenizer.json`);")
    w("- `special` (only where the text holds added-token text): tiktoken `encode(NFC(text), allowed_special=\"all\")`")
    w("  with the 22 Qwen2.5-VL added tokens (151643..151664), i.e. NFC first, then added tokens are matched;")
    w("- `nfc_differs_hf: true`: HF tokenizers' NFC differs from Python's (HF's tables are older); the ids follow")
    w("  Python (the newer Unicode version), HF's own output differs;")
    w("- `special_split_first_differs: true`: HF matches added tokens in the raw text before normalizing, tiktoken")
    w("  (and `special`) normalizes first; these strings are where the two orders give different ids; `special_split_first`")
    w("  holds the ids in HF's order with Python's NFC, which ftact follows (tokenizer.json marks the added tokens `\"normalized\": false`).\n")
    w("Every `ids`/`tiny`/`special` was checked against HF tokenizers (`presets/qwen2-tokenizer/tokenizer.json.gz`")
    w("with `added_tokens` emptied, resp. kept, and `presets/tiny/tokenizer.json`, `encode(text, add_special_tokens=False)`):")
    w("all agree except the flagged lines, and tiktoken's `decode_bytes` of each id list is `NFC(text)` in UTF-8.\n")
    w("## Regenerate\n")
    w("```")
    w("pip install tiktoken tokenizers && pip download --no-deps dashscope   # dashscope-2.0.2-py3-none-any.whl")
    w("python3 tools/reference/gen_qwen2_tokenizer.py --wheel dashscope-2.0.2-py3-none-any.whl")
    w("python3 tools/reference/gen_tokenizer_corpus.py --wheel dashscope-2.0.2-py3-none-any.whl")
    w("```\n")
    w(f"Generated with tiktoken {tk_ver}, tokenizers {hf_ver}, Python {sys.version.split()[0]} "
      f"(unicodedata {unicodedata.unidata_version}), seed {SEED}.\n")
    w("## Counts\n")
    w("| category | strings | code points | ids |")
    w("|---|---:|---:|---:|")
    for c in CATEGORIES:
        s, cp, ids = stats[c]
        w(f"| {c} | {s} | {cp} | {ids} |")
    w(f"| **total** | {n} | {sum(v[1] for v in stats.values())} | {sum(v[2] for v in stats.values())} |\n")
    w(f"{n_sp} strings have `special`. Categories: `decompositions` = NFD of every character with a canonical")
    w("decomposition (four per string, Hangul syllables aside); `ccc_marks` = every character with a nonzero")
    w("canonical combining class as `q` + mark + U+0334 (ccc 1; `q` + U+0301 + mark for ccc-1 marks), which NFC")
    w("must reorder; `new_marks` = marks added in Unicode 7..14 mixed with older ones; `random_bmp`/`random_supp` =")
    w("code points with `unicodedata.category(c) != \"Cn\"` (Unicode 14), surrogates excluded.\n")
    w(f"## HF tokenizers vs Python NFC ({len(nfc_diff)} strings)\n")
    w("HF tokenizers' NFC does not know the combining classes of marks added after Unicode 9 (it treats them")
    w("as starters, so it does not reorder around them) nor the Dives Akuru composition U+11935 U+11930 -> U+11938")
    n_same = sum(1 for d in nfc_diff if d[4])
    w(f"(Unicode 13). The fixture follows Python; HF's ids differ from `ids` in {len(nfc_diff) - n_same} of them.\n")
    w("Strings longer than 12 code points are shown as a window around the first difference (`[k]` = its index).\n")
    w("| category | text | Python NFC | HF NFC |")
    w("|---|---|---|---|")
    for s, cat, a, b, same in nfc_diff:
        if max(len(s), len(a), len(b)) <= 12:
            w(f"| {cat} | {esc(s)} | {esc(a)} | {esc(b)} |")
            continue
        k = next((j for j in range(min(len(a), len(b))) if a[j] != b[j]), min(len(a), len(b)))
        lo = max(0, k - 2)
        win = lambda t: (f"[{lo}] " if lo else "") + esc(t[lo:lo + 8]) + (" …" if len(t) > lo + 8 else "")
        w(f"| {cat} | {len(s)} code points | {win(a)} | {win(b)} |")
    w("")
    w(f"## Added tokens: normalize first vs split first ({len(split_diff)} strings)\n")
    w("`>` + U+0338 composes to U+226F under NFC, so after NFC the token's closing `>` is gone and tiktoken does")
    w("not see the added token; HF splits the raw text first. `special` follows tiktoken; HF's ids were checked")
    w("to equal a tiktoken simulation of split-then-normalize.\n")
    for s, a, b in split_diff:
        w(f"- {esc(s, 30)}: tiktoken {a}, HF {b}")
    w("")
    return "\n".join(out)


if __name__ == "__main__":
    main()
