"""JSON-schema constrained decoding for in-process engines, with lm-format-enforcer.

Built on lm-format-enforcer's core (`TokenEnforcer`, `JsonSchemaParser`), not on its
transformers integration, which imports a module transformers 5 no longer has and decodes the
whole vocabulary token by token. What this module changes, and why:

- The vocabulary leaves out tokens that must never appear in an answer: control characters
  (raw ones are invalid inside JSON strings, and as whitespace they let a random model loop),
  backslashes (so no escape sequence can produce a control character or a lone surrogate),
  incomplete UTF-8 byte pieces (they decode to U+FFFD alone) and the tokenizer's added tokens.
- No whitespace outside strings (like vLLM's `disable_any_whitespace`); strings keep single
  spaces but cannot start with one (the library would leave it out of maxLength and pattern
  checks).
- No object closing right after a comma (the library allows `{"a":1,}` when keys are optional).
- Properties are written in the schema's order, as the vLLM engines' grammars do.
- Numbers honour minimum/maximum/exclusiveMinimum/exclusiveMaximum (lm-format-enforcer 0.11
  ignores them, and an unbounded random number never ends) and are written with at most
  MAX_INTEGER_DIGITS digits before the point and MAX_FRACTION_DIGITS after it, no exponent.
- Strings with a `pattern` are matched against the whole vocabulary with numpy, per regex
  state, instead of the library's character-by-character walk of the token tree (seconds per
  token with Qwen's 151k tokens and a pattern such as `[A-Za-z0-9 ,'()/-]{1,79}`).

Relies on lm-format-enforcer 0.11's parser internals (checked by tests/backends/test_hf_backend.py).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from decimal import ROUND_CEILING, Decimal
from functools import lru_cache
from typing import Any

import numpy as np
import torch
from interegular.fsm import FSM, anything_else
from lmformatenforcer import (
    CharacterLevelParser,
    CharacterLevelParserConfig,
    JsonSchemaParser,
    TokenEnforcer,
    TokenEnforcerTokenizerData,
    UnionParser,
    jsonschemaparser,
)
from lmformatenforcer.consts import WHITESPACE_CHARACTERS
from lmformatenforcer.exceptions import LMFormatEnforcerException
from lmformatenforcer.external.jsonschemaobject import JsonSchemaObject
from lmformatenforcer.tokenlist import TokenList

MAX_INTEGER_DIGITS = 15  # every such integer is exact as a float64
MAX_FRACTION_DIGITS = 4
MAX_CONSECUTIVE_WHITESPACES = 1  # inside strings without a pattern

AllowedTokens = Callable[[Sequence[int]], torch.Tensor]


class GrammarError(ValueError):
    """The schema uses something the grammar cannot enforce."""


class JsonGrammar:
    """Constrains a tokenizer's output to JSON documents valid under a schema.

    Building it indexes the vocabulary (seconds for Qwen's 151k tokens), so make one per
    tokenizer and ask it for one `allowed_tokens` function per generated sequence.
    """

    def __init__(self, tokenizer: Any, end_token_id: int) -> None:
        tokens = _answer_tokens(tokenizer)
        self._data = TokenEnforcerTokenizerData(
            # Every kept token decodes on its own, so all count as "new word" tokens: the library
            # then reads their text from this list instead of decoding the sequence at each step.
            regular_tokens=[(token_id, text, True) for token_id, text in tokens],
            decoder=lambda ids: tokenizer.decode(ids, clean_up_tokenization_spaces=False),
            eos_token_id=end_token_id,
            use_bitmask=False,
            vocab_size=len(tokenizer),  # not the model's padded size: padding ids must stay banned
        )
        self._config = CharacterLevelParserConfig(
            alphabet=self._data.tokenizer_alphabet,
            max_consecutive_whitespaces=MAX_CONSECUTIVE_WHITESPACES,
            force_json_field_order=True,
        )
        self._vocabulary = _Vocabulary(tokens)
        self._leading_space = np.zeros(len(tokenizer), dtype=bool)
        self._leading_space[[token_id for token_id, text in tokens if text[0] in WHITESPACE_CHARACTERS]] = True
        self._patterns: dict[str, _PatternIndex] = {}

    def allowed_tokens(self, schema: dict[str, Any]) -> AllowedTokens:
        """A function from the token ids so far (prompt included) to the ids allowed next."""
        _check_supported(schema)
        try:
            parser = _CompactJson(JsonSchemaParser(schema, self._config))
        except (LMFormatEnforcerException, ValueError, TypeError, KeyError) as e:
            raise GrammarError(f"unsupported JSON schema: {e}") from e
        enforcer = _Enforcer(self._data, parser, self._pattern_index, self._leading_space)
        parser.config = self._config  # TokenEnforcer replaced it with one made from the alphabet alone
        return enforcer.allowed

    def _pattern_index(self, string: jsonschemaparser.StringParsingState) -> _PatternIndex:
        if string.pattern not in self._patterns:
            fsm = string.regex_parser.context.pattern
            self._patterns[string.pattern] = _PatternIndex(fsm, self._config.alphabet, self._vocabulary)
        return self._patterns[string.pattern]


_GRAMMARS: dict[tuple[int, int], JsonGrammar] = {}


def json_grammar(tokenizer: Any, end_token_id: int) -> JsonGrammar:
    """This process's JsonGrammar for the tokenizer: building one takes seconds, so backends loaded again on the
    same tokenizer (another run in this process, an adapter, a merged checkpoint) share it. Tokenizers are the
    same when their whole definition is (vocabulary, merges, decoder, added tokens: tokenizers' own JSON)."""
    backend = getattr(tokenizer, "backend_tokenizer", None)
    if backend is None:  # not a fast tokenizer: nothing cheap identifies it
        return JsonGrammar(tokenizer, end_token_id)
    key = (hash(backend.to_str()), end_token_id)
    if key not in _GRAMMARS:
        _GRAMMARS[key] = JsonGrammar(tokenizer, end_token_id)
    return _GRAMMARS[key]


def _answer_tokens(tokenizer: Any) -> list[tuple[int, str]]:
    """(id, text) of every token that may appear in an answer (see the module docstring)."""
    added = set(tokenizer.added_tokens_decoder)
    ids = [i for i in range(len(tokenizer)) if i not in added]
    texts = tokenizer.batch_decode([[i] for i in ids], clean_up_tokenization_spaces=False)
    return [
        (token_id, text)
        for token_id, text in zip(ids, texts, strict=True)
        if text and "\ufffd" not in text and "\\" not in text and min(text) >= " "
    ]


def _check_supported(schema: Any) -> None:
    """Refuse constraints that would silently go unenforced, rather than emit invalid answers."""
    if isinstance(schema, list):
        for item in schema:
            _check_supported(item)
        return
    if not isinstance(schema, dict):
        return
    for key in ("multipleOf", "uniqueItems", "format"):
        if schema.get(key):
            raise GrammarError(f"unsupported JSON schema: {key!r} cannot be enforced while decoding")
    if "pattern" in schema and ("minLength" in schema or "maxLength" in schema):
        raise GrammarError(
            "unsupported JSON schema: a string with both a pattern and a length bound (put the bound in the pattern)"
        )
    for key, value in schema.items():
        if key in ("properties", "$defs", "definitions", "patternProperties"):
            _check_supported(list(value.values()))  # names are keys here, not keywords
        elif key not in ("enum", "const", "default", "examples"):
            _check_supported(value)


# --- numbers -------------------------------------------------------------------------------


@dataclass(frozen=True)
class NumberRange:
    """The JSON numbers a number/integer schema allows, as the decimal texts the decoder may write."""

    integer: bool
    low: Decimal | None = None
    low_inclusive: bool = True
    high: Decimal | None = None
    high_inclusive: bool = True

    @classmethod
    def from_schema(cls, schema: JsonSchemaObject) -> NumberRange:
        def bound(value: object) -> Decimal | None:
            # str of a float (or of the library's int/float wrapper) is the shortest decimal that
            # round-trips, i.e. the number a JSON reader compares answers with
            return None if value is None else Decimal(str(value))

        low_inclusive = schema.exclusiveMinimum is None
        high_inclusive = schema.exclusiveMaximum is None
        low = schema.minimum if low_inclusive else schema.exclusiveMinimum
        high = schema.maximum if high_inclusive else schema.exclusiveMaximum
        return cls(schema.type == "integer", bound(low), low_inclusive, bound(high), high_inclusive)

    @property
    def step(self) -> Decimal:
        """Distance between neighbouring writable numbers."""
        return Decimal(1) if self.integer else Decimal(10) ** -MAX_FRACTION_DIGITS

    @lru_cache(maxsize=2**16)  # noqa: B019 - the library asks again for every token-tree node it explores
    def next_characters(self, text: str) -> str:
        """The characters that keep `text` the beginning of an allowed number."""
        return "".join(c for c in "-0123456789." if self._can_extend(text + c))

    def allows(self, text: str) -> bool:
        """Whether `text` is a complete allowed number."""
        parts = self._parse(text)
        if parts is None or not parts[1] or parts[2] == "":
            return False
        value = Decimal(text)
        return not (parts[0] and value == 0) and self._in_range(value)

    def _parse(self, text: str) -> tuple[bool, str, str | None] | None:
        """(negative, integer digits, fraction digits or None without a point), or None if no
        allowed number can start with `text`'s syntax."""
        negative = text.startswith("-")
        whole, point, fraction = text[negative:].partition(".")
        if not set(whole + fraction) <= set("0123456789") or len(whole) > MAX_INTEGER_DIGITS:
            return None
        if len(whole) > 1 and whole[0] == "0":
            return None
        if point and (self.integer or not whole or len(fraction) > MAX_FRACTION_DIGITS):
            return None
        return negative, whole, fraction if point else None

    def _magnitudes(self, whole: str, fraction: str | None) -> Iterator[tuple[Decimal, Decimal]]:
        """Closed intervals of the absolute values of the numbers that start with these digits."""
        step = self.step
        if fraction is not None:
            low = Decimal(f"{whole}.{fraction or '0'}")
            yield low, low + Decimal(10) ** -len(fraction) - step
        elif not whole:
            yield Decimal(0), Decimal(10) ** MAX_INTEGER_DIGITS - step
        elif whole == "0":
            yield Decimal(0), 1 - step
        else:
            for extra_digits in range(MAX_INTEGER_DIGITS - len(whole) + 1):
                scale = Decimal(10) ** extra_digits
                yield int(whole) * scale, (int(whole) + 1) * scale - step

    def _can_extend(self, text: str) -> bool:
        parts = self._parse(text)
        if parts is None:
            return False
        negative, whole, fraction = parts
        for low, high in self._magnitudes(whole, fraction):
            # a minus sign needs a non-zero magnitude: "-0" is legal JSON but a needless answer
            interval = (-high, -max(low, self.step)) if negative else (low, high)
            if self._hits(*interval):
                return True
        return False

    def _hits(self, low: Decimal, high: Decimal) -> bool:
        """Whether some writable number in [low, high] (both on the step grid) is in range."""
        step = self.step
        start = low if self.low is None else max(low, self.low)
        candidate = (start / step).to_integral_value(rounding=ROUND_CEILING) * step
        if not self.low_inclusive and candidate == self.low:
            candidate += step
        return candidate <= high and self._in_range(candidate)

    def _in_range(self, value: Decimal) -> bool:
        if self.low is not None and (value < self.low or (value == self.low and not self.low_inclusive)):
            return False
        return self.high is None or value < self.high or (value == self.high and self.high_inclusive)


class _NumberState(jsonschemaparser.PrimitiveParsingState):
    """lm-format-enforcer parser state for one number of a `NumberRange`."""

    def __init__(self, root: JsonSchemaParser, numbers: NumberRange) -> None:
        super().__init__(root)
        self.numbers = numbers

    def _clone(self) -> _NumberState:
        clone = _NumberState(self.root, self.numbers)
        clone.parsed_string = self.parsed_string
        return clone

    def get_allowed_characters(self) -> str:
        return self.numbers.next_characters(self.parsed_string)

    def can_end(self) -> bool:
        return self.numbers.allows(self.parsed_string)


_library_get_parser = jsonschemaparser.get_parser


def _get_parser(parsing_state: JsonSchemaParser, value_schema: JsonSchemaObject) -> Any:
    """lm-format-enforcer's value-parser factory, with bounded numbers (see the module docstring)."""
    plain_number = (
        value_schema.type in ("number", "integer")
        and not (value_schema.enum or value_schema.anyOf or value_schema.allOf or value_schema.oneOf)
        and "const" not in (value_schema.extras or {})
    )
    if plain_number:
        return _NumberState(parsing_state, NumberRange.from_schema(value_schema))
    return _library_get_parser(parsing_state, value_schema)


# The library looks the factory up as a module global at every value, so replacing it there is
# the one hook it offers. Only plain number/integer schemas take the new path.
jsonschemaparser.get_parser = _get_parser


# --- whitespace and commas -----------------------------------------------------------------


class _CompactJson(CharacterLevelParser):
    """The library's JSON parser (or a union of them, after an anyOf) allowing no whitespace outside
    strings or at their start, and no closing bracket after a comma."""

    def __init__(self, inner: CharacterLevelParser) -> None:
        self.inner = inner

    @property
    def config(self) -> CharacterLevelParserConfig:
        return self.inner.config

    @config.setter
    def config(self, config: CharacterLevelParserConfig) -> None:
        self.inner.config = config

    def add_character(self, new_character: str) -> _CompactJson:
        return _CompactJson(self.inner.add_character(new_character))

    def get_allowed_characters(self) -> str:
        return _allowed_characters(self.inner)

    def can_end(self) -> bool:
        return self.inner.can_end()

    def shortcut_key(self) -> Any:
        return self.inner.shortcut_key()

    def cache_key(self) -> Any:
        return self.inner.cache_key()


def _allowed_characters(parser: CharacterLevelParser) -> str:
    if isinstance(parser, UnionParser):
        return "".join({c for option in parser.parsers for c in _allowed_characters(option)})
    characters = parser.get_allowed_characters()
    if isinstance(parser, JsonSchemaParser):
        string = _open_string(parser)
        if string is None or not string.parsed_string:  # see _Enforcer for strings' first characters
            characters = "".join(c for c in characters if c not in WHITESPACE_CHARACTERS)
        if string is None and parser.last_non_whitespace_character == ",":
            # the library lets an object close right after a comma when its remaining keys are optional
            characters = characters.replace("}", "").replace("]", "")
    return characters


def _open_string(parser: JsonSchemaParser) -> jsonschemaparser.StringParsingState | None:
    """The quoted string being written, if the parser is inside one."""
    top = parser.object_stack[-1] if parser.object_stack else None
    if (
        isinstance(top, jsonschemaparser.StringParsingState)
        and top.require_closing_quote  # not a bare literal such as true, null or a numeric enum
        and top.seen_opening_quote
        and not top.seen_closing_quote
    ):
        return top
    return None


# --- strings with a pattern ----------------------------------------------------------------


class _Vocabulary:
    """The answer tokens laid out for matching all of them at once, up to their first quote.

    Tokens are sorted by the length of their text before the first '"' (longest first), so the
    tokens still matching at character position p are a prefix of the arrays.
    """

    def __init__(self, tokens: list[tuple[int, str]]) -> None:
        heads = [(token_id, *text.partition('"')) for token_id, text in tokens]
        heads.sort(key=lambda head: -len(head[1]))
        self.ids = np.array([token_id for token_id, *_ in heads], dtype=np.int64)
        self.quoted = np.array([bool(quote) for _, _, quote, _ in heads])
        self.after_quote = [rest for *_, rest in heads]
        lengths = np.array([len(before) for _, before, *_ in heads], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        # tokens_longer_than[p] = how many tokens have more than p characters before the quote
        self.tokens_longer_than = np.searchsorted(-lengths, -np.arange(int(lengths.max(initial=0))), side="left")
        text = "".join(before for _, before, *_ in heads)
        codes = np.frombuffer(text.encode("utf-32-le"), dtype=np.uint32)
        unique, self.character_index = np.unique(codes, return_inverse=True)
        self.characters = [chr(c) for c in unique]


class _PatternIndex:
    """Which tokens may come next inside a string constrained by one regex, per regex state."""

    def __init__(self, fsm: FSM, alphabet: str, vocabulary: _Vocabulary) -> None:
        states = sorted(fsm.states)
        self._state = {state: i for i, state in enumerate(states)}
        self._fsm = fsm
        self._vocabulary = vocabulary
        dead = len(states)
        symbols = fsm.alphabet.by_transition
        blocked = len(symbols)  # a symbol for characters the string may not hold
        self._table = np.full((dead + 1, blocked + 1), dead, dtype=np.int64)
        for state, moves in fsm.map.items():
            for symbol, target in moves.items():
                self._table[self._state[state], symbol] = self._state[target]
        self._final = np.zeros(dead + 1, dtype=bool)
        self._final[[self._state[state] for state in fsm.finals]] = True
        self._dead = dead

        # A string character's regex symbol: its own, else "anything else" if the library's RegexParser
        # would allow it (characters of the tokenizer alphabet), else blocked. Quotes and backslashes
        # never occur inside a pattern string.
        explicit = {
            c: symbol for symbol, chars in symbols.items() for c in chars if c is not anything_else and c not in '"\\'
        }
        other = next((symbol for symbol, chars in symbols.items() if anything_else in chars), None)
        others = set(alphabet) - set(explicit) - set('"\\') if other is not None else set()
        self._symbols = np.array(
            [explicit.get(c, other if c in others else blocked) for c in vocabulary.characters], dtype=np.int64
        )[vocabulary.character_index]
        # one character per symbol, to write a completion of the regex
        self._example = {symbol: c for c, symbol in explicit.items()} | ({other: min(others)} if others else {})
        self._by_state: dict[int, tuple[np.ndarray, list[tuple[int, str]]]] = {}

    def tokens(self, state: int) -> tuple[np.ndarray, list[tuple[int, str]]]:
        """From a regex state: ids of the tokens that stay inside the string, and (id, text after
        the quote) of the tokens that close the string where the regex may end."""
        if state not in self._by_state:
            v = self._vocabulary
            current = np.full(len(v.ids), self._state[state], dtype=np.int64)
            for position, count in enumerate(v.tokens_longer_than):
                current[:count] = self._table[current[:count], self._symbols[v.offsets[:count] + position]]
            alive = current != self._dead
            inside = v.ids[alive & ~v.quoted].astype(np.int32)  # half the memory of the cache
            closing = np.flatnonzero(alive & v.quoted & self._final[current])
            self._by_state[state] = inside, [(int(v.ids[i]), v.after_quote[i]) for i in closing]
        return self._by_state[state]

    def completion(self, state: int) -> str:
        """A shortest text that takes the regex from `state` to an accepting state."""
        paths = {state: ""}
        frontier = [state]
        while frontier:
            done = next((current for current in frontier if current in self._fsm.finals), None)
            if done is not None:
                return paths[done]
            following = []
            for current in frontier:
                for symbol, target in self._fsm.map.get(current, {}).items():
                    if target not in paths and symbol in self._example:
                        paths[target] = paths[current] + self._example[symbol]
                        following.append(target)
            frontier = following
        raise GrammarError("a string pattern cannot be completed without quotes or backslashes")


class _Enforcer(TokenEnforcer):
    """TokenEnforcer with the fast path for strings with a pattern, and no whitespace to start a string."""

    def __init__(
        self,
        data: TokenEnforcerTokenizerData,
        parser: _CompactJson,
        pattern_index: Callable[[jsonschemaparser.StringParsingState], _PatternIndex],
        leading_space: np.ndarray,
    ) -> None:
        super().__init__(data, parser)
        self._pattern_index = pattern_index
        self._leading_space = leading_space  # per token id: does its text start with whitespace
        # Whether a text may follow a closing quote, per stack under the string. It does not depend
        # on the string's content, and every state stays alive in prefix_states, so ids are stable.
        self._after_string: dict[tuple[int, ...], dict[str, bool]] = {}

    def allowed(self, token_ids: Sequence[int]) -> torch.Tensor:
        allowed = self.get_allowed_tokens(list(token_ids)).allowed_tokens
        return allowed if isinstance(allowed, torch.Tensor) else torch.tensor(allowed, dtype=torch.long)

    def _compute_allowed_tokens(self, state_tokens: tuple[int, ...], state: TokenEnforcer.OutputTensorState) -> None:
        inner = state.parser.inner if isinstance(state.parser, _CompactJson) else None
        string = _open_string(inner) if isinstance(inner, JsonSchemaParser) else None
        if string is not None and string.regex_parser is not None:
            ids = self._pattern_tokens(state.parser, inner, string)
        else:
            super()._compute_allowed_tokens(state_tokens, state)
            if string is None or string.parsed_string:
                return
            ids = np.asarray(state.allowed_tokens.allowed_tokens, dtype=np.int64)
        if not string.parsed_string:
            # The library leaves whitespace at the start of a string out of its length and pattern
            # checks, so a string could break them: let strings start with something else.
            ids = ids[~self._leading_space[ids]]
        state.allowed_tokens = TokenList(False, self.vocab_size)
        state.allowed_tokens.allowed_tokens = torch.from_numpy(ids)

    def _pattern_tokens(
        self, parser: CharacterLevelParser, inner: JsonSchemaParser, string: jsonschemaparser.StringParsingState
    ) -> np.ndarray:
        index = self._pattern_index(string)
        regex_state = string.regex_parser.current_state
        inside, closing = index.tokens(regex_state)
        follows = self._after_string.setdefault(tuple(map(id, inner.object_stack[:-1])), {})
        closed: list[CharacterLevelParser] = []  # the parser after the string, made on first need

        def may_follow(text: str) -> bool:
            if text not in follows:
                if not closed:
                    closed.append(_feed(parser, index.completion(regex_state) + '"'))
                follows[text] = _accepts(closed[0], text)
            return follows[text]

        closers = np.array([token_id for token_id, rest in closing if may_follow(rest)], dtype=np.int64)
        return np.concatenate([inside.astype(np.int64), closers])


def _feed(parser: CharacterLevelParser, text: str) -> CharacterLevelParser:
    for c in text:
        parser = parser.add_character(c)
    return parser


def _accepts(parser: CharacterLevelParser, text: str) -> bool:
    for c in text:
        if c not in parser.get_allowed_characters():
            return False
        parser = parser.add_character(c)
    return True
