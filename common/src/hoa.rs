//! Deterministic ω-automata in the Hanoi Omega-Automata format (HOA v1, what Spot, Owl and
//! Rabinizer write), turned into ddabs's automaton with transition priorities 1, 2, 3
//! ([`crate::ltl::Dfa`], fragment `Parity`).
//!
//! Accepted: Büchi, generalized Büchi, co-Büchi and parity acceptance (min or max, even or odd,
//! recognised from the `Acceptance:` line whether or not `acc-name:` is given), state- or
//! transition-based acceptance marks, explicit edge labels over the named propositions (`t`,
//! `f`, proposition numbers, `!`, `&`, `|`, parentheses). Determinism is checked letter by
//! letter, not taken from `properties:`; a letter no edge takes goes to a rejecting sink. Refused,
//! with line and column: several `Start:` lines or a conjunction of start states (alternation),
//! universal branching (`&` in a destination), implicit labels, aliases, other acceptance
//! conditions (Rabin, Streett, ...), and a parity condition that needs more than three
//! priorities.

use crate::ltl::{minimise, Dfa, Fragment, MAX_PROPS, MAX_STATES};

/// An error in a HOA file, at a line and column (1-based).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("automaton, line {line}, column {col}: {msg}")]
pub struct HoaError {
    /// Line.
    pub line: usize,
    /// Column.
    pub col: usize,
    /// What is wrong.
    pub msg: String,
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Header(String),
    Int(u64),
    Str(String),
    Ident(String),
    Sym(char),
    Body,
    End,
    Eof,
}

struct Lexer {
    toks: Vec<(Tok, usize, usize)>,
}

fn lex(text: &str) -> Result<Lexer, HoaError> {
    let mut toks = Vec::new();
    let (mut line, mut col) = (1usize, 1usize);
    let chars: Vec<char> = text.chars().collect();
    let mut i = 0;
    let err = |line, col, msg: String| HoaError { line, col, msg };
    while i < chars.len() {
        let c = chars[i];
        let (l0, c0) = (line, col);
        let adv = |i: &mut usize, line: &mut usize, col: &mut usize| {
            if chars[*i] == '\n' {
                *line += 1;
                *col = 1;
            } else {
                *col += 1;
            }
            *i += 1;
        };
        if c.is_whitespace() {
            adv(&mut i, &mut line, &mut col);
        } else if c == '/' && chars.get(i + 1) == Some(&'*') {
            while i < chars.len() && !(chars[i] == '*' && chars.get(i + 1) == Some(&'/')) {
                adv(&mut i, &mut line, &mut col);
            }
            if i >= chars.len() {
                return Err(err(l0, c0, "a comment that never ends".into()));
            }
            adv(&mut i, &mut line, &mut col);
            adv(&mut i, &mut line, &mut col);
        } else if c == '"' {
            adv(&mut i, &mut line, &mut col);
            let mut s = String::new();
            while i < chars.len() && chars[i] != '"' {
                if chars[i] == '\\' && i + 1 < chars.len() {
                    adv(&mut i, &mut line, &mut col);
                }
                s.push(chars[i]);
                adv(&mut i, &mut line, &mut col);
            }
            if i >= chars.len() {
                return Err(err(l0, c0, "a string that never ends".into()));
            }
            adv(&mut i, &mut line, &mut col);
            toks.push((Tok::Str(s), l0, c0));
        } else if c.is_ascii_digit() {
            let mut v: u64 = 0;
            while i < chars.len() && chars[i].is_ascii_digit() {
                v = v
                    .checked_mul(10)
                    .and_then(|v| v.checked_add(chars[i] as u64 - '0' as u64))
                    .ok_or_else(|| err(l0, c0, "a number too large".into()))?;
                adv(&mut i, &mut line, &mut col);
            }
            toks.push((Tok::Int(v), l0, c0));
        } else if c.is_alphabetic() || c == '_' || c == '-' && chars.get(i + 1) == Some(&'-') {
            let mut s = String::new();
            while i < chars.len()
                && (chars[i].is_alphanumeric() || matches!(chars[i], '_' | '-' | '.'))
            {
                s.push(chars[i]);
                adv(&mut i, &mut line, &mut col);
            }
            if i < chars.len() && chars[i] == ':' {
                adv(&mut i, &mut line, &mut col);
                toks.push((Tok::Header(s), l0, c0));
            } else {
                match s.as_str() {
                    "--BODY--" => toks.push((Tok::Body, l0, c0)),
                    "--END--" => toks.push((Tok::End, l0, c0)),
                    _ => toks.push((Tok::Ident(s), l0, c0)),
                }
            }
        } else if "[]{}()!&|@".contains(c) {
            toks.push((Tok::Sym(c), l0, c0));
            adv(&mut i, &mut line, &mut col);
        } else {
            return Err(err(l0, c0, format!("unexpected character {c:?}")));
        }
    }
    Ok(Lexer { toks })
}

/// An edge label: a Boolean formula over proposition numbers.
#[derive(Clone, Debug)]
enum Label {
    Const(bool),
    Ap(usize),
    Not(Box<Label>),
    And(Box<Label>, Box<Label>),
    Or(Box<Label>, Box<Label>),
}

impl Label {
    fn eval(&self, letter: u64) -> bool {
        match self {
            Label::Const(b) => *b,
            Label::Ap(i) => letter >> i & 1 == 1,
            Label::Not(a) => !a.eval(letter),
            Label::And(a, b) => a.eval(letter) && b.eval(letter),
            Label::Or(a, b) => a.eval(letter) || b.eval(letter),
        }
    }
}

/// The acceptance condition as a formula over the sets.
#[derive(Clone, Debug, PartialEq)]
enum Acc {
    Const(bool),
    Inf(u32),
    Fin(u32),
    And(Box<Acc>, Box<Acc>),
    Or(Box<Acc>, Box<Acc>),
}

struct P {
    toks: Vec<(Tok, usize, usize)>,
    at: usize,
    depth: usize,
}

impl P {
    fn peek(&self) -> &Tok {
        self.toks.get(self.at).map_or(&Tok::Eof, |t| &t.0)
    }

    fn here(&self) -> (usize, usize) {
        self.toks
            .get(self.at)
            .or(self.toks.last())
            .map_or((1, 1), |t| (t.1, t.2))
    }

    fn err<T>(&self, msg: impl Into<String>) -> Result<T, HoaError> {
        let (line, col) = self.here();
        Err(HoaError {
            line,
            col,
            msg: msg.into(),
        })
    }

    fn next(&mut self) -> Tok {
        let t = self.peek().clone();
        self.at += 1;
        t
    }

    fn int(&mut self, what: &str) -> Result<u64, HoaError> {
        match self.peek().clone() {
            Tok::Int(v) => {
                self.at += 1;
                Ok(v)
            }
            _ => self.err(format!("expected {what} (a number)")),
        }
    }

    fn sym(&mut self, c: char) -> Result<(), HoaError> {
        if *self.peek() == Tok::Sym(c) {
            self.at += 1;
            Ok(())
        } else {
            self.err(format!("expected `{c}`"))
        }
    }

    fn deeper(&mut self) -> Result<(), HoaError> {
        self.depth += 1;
        if self.depth > 256 {
            return self.err("nested more than 256 deep");
        }
        Ok(())
    }

    fn label_or(&mut self, aps: usize) -> Result<Label, HoaError> {
        self.deeper()?;
        let mut l = self.label_and(aps)?;
        while *self.peek() == Tok::Sym('|') {
            self.at += 1;
            l = Label::Or(Box::new(l), Box::new(self.label_and(aps)?));
        }
        self.depth -= 1;
        Ok(l)
    }

    fn label_and(&mut self, aps: usize) -> Result<Label, HoaError> {
        let mut l = self.label_atom(aps)?;
        while *self.peek() == Tok::Sym('&') {
            self.at += 1;
            l = Label::And(Box::new(l), Box::new(self.label_atom(aps)?));
        }
        Ok(l)
    }

    fn label_atom(&mut self, aps: usize) -> Result<Label, HoaError> {
        self.deeper()?;
        let out = match self.peek().clone() {
            Tok::Ident(s) if s == "t" => {
                self.at += 1;
                Label::Const(true)
            }
            Tok::Ident(s) if s == "f" => {
                self.at += 1;
                Label::Const(false)
            }
            Tok::Int(v) => {
                if v as usize >= aps {
                    return self.err(format!("proposition {v}, but AP: declares {aps}"));
                }
                self.at += 1;
                Label::Ap(v as usize)
            }
            Tok::Sym('!') => {
                self.at += 1;
                Label::Not(Box::new(self.label_atom(aps)?))
            }
            Tok::Sym('(') => {
                self.at += 1;
                let l = self.label_or(aps)?;
                self.sym(')')?;
                l
            }
            Tok::Sym('@') => return self.err("aliases (@name) are not supported"),
            _ => return self.err("expected a label: t, f, a proposition number, !, ("),
        };
        self.depth -= 1;
        Ok(out)
    }

    fn acc_or(&mut self) -> Result<Acc, HoaError> {
        self.deeper()?;
        let mut a = self.acc_and()?;
        while *self.peek() == Tok::Sym('|') {
            self.at += 1;
            a = Acc::Or(Box::new(a), Box::new(self.acc_and()?));
        }
        self.depth -= 1;
        Ok(a)
    }

    fn acc_and(&mut self) -> Result<Acc, HoaError> {
        let mut a = self.acc_atom()?;
        while *self.peek() == Tok::Sym('&') {
            self.at += 1;
            a = Acc::And(Box::new(a), Box::new(self.acc_atom()?));
        }
        Ok(a)
    }

    fn acc_atom(&mut self) -> Result<Acc, HoaError> {
        self.deeper()?;
        let out = match self.next() {
            Tok::Ident(s) if s == "t" => Acc::Const(true),
            Tok::Ident(s) if s == "f" => Acc::Const(false),
            Tok::Ident(s) if s == "Inf" || s == "Fin" => {
                self.sym('(')?;
                if *self.peek() == Tok::Sym('!') {
                    return self
                        .err("complemented acceptance sets (Inf(!n), Fin(!n)) are not supported");
                }
                let n = self.int("an acceptance set")? as u32;
                self.sym(')')?;
                if s == "Inf" {
                    Acc::Inf(n)
                } else {
                    Acc::Fin(n)
                }
            }
            Tok::Sym('(') => {
                let a = self.acc_or()?;
                self.sym(')')?;
                a
            }
            _ => {
                self.at -= 1;
                return self.err("expected Inf(n), Fin(n), t, f or (");
            }
        };
        self.depth -= 1;
        Ok(out)
    }
}

/// How the marks of a transition become priorities.
enum Kind {
    /// Büchi over the given sets (generalized when several): degeneralised with a counter.
    Buchi(Vec<u32>),
    /// co-Büchi: a marked transition is bad.
    CoBuchi(u32),
    /// Parity: the rank of each set in the min-even order, and the rank of unmarked
    /// transitions (squeezed to 1, 2, 3 once the transitions' ranks are known).
    Parity(Vec<u32>, u32),
    /// Every run accepts (`t`) or none does (`f`).
    All(bool),
}

/// The canonical parity formula of `k` sets, as HOA writes it: `min even` is
/// `Inf(0) | (Fin(1) & (Inf(2) | ...))`; `max` runs from set k - 1 down; `odd` starts with Fin.
fn parity_formula(k: u32, min: bool, even: bool) -> Acc {
    let order: Vec<u32> = if min {
        (0..k).collect()
    } else {
        (0..k).rev().collect()
    };
    let accepting = |s: u32| s.is_multiple_of(2) == even;
    let mut f: Option<Acc> = None;
    for &s in order.iter().rev() {
        let atom = if accepting(s) {
            Acc::Inf(s)
        } else {
            Acc::Fin(s)
        };
        f = Some(match f {
            None => atom,
            Some(rest) if accepting(s) => Acc::Or(Box::new(atom), Box::new(rest)),
            Some(rest) => Acc::And(Box::new(atom), Box::new(rest)),
        });
    }
    f.unwrap_or(Acc::Const(even))
}

fn classify(acc: &Acc, sets: u32) -> Option<Kind> {
    fn infs(a: &Acc, out: &mut Vec<u32>) -> bool {
        match a {
            Acc::Inf(n) => {
                out.push(*n);
                true
            }
            Acc::And(x, y) => infs(x, out) && infs(y, out),
            _ => false,
        }
    }
    match acc {
        Acc::Const(b) => return Some(Kind::All(*b)),
        Acc::Fin(n) => return Some(Kind::CoBuchi(*n)),
        _ => {}
    }
    let mut v = Vec::new();
    if infs(acc, &mut v) {
        return Some(Kind::Buchi(v));
    }
    // parity of `sets` colours, any of the four conventions
    for min in [true, false] {
        for even in [true, false] {
            if sets == 0 || *acc != parity_formula(sets, min, even) {
                continue;
            }
            // each set's rank in the min-even order (smaller decides, even accepts)
            let rank = |s: u32| -> u32 {
                let r = if min { s } else { sets - 1 - s };
                let accepting = s.is_multiple_of(2) == even;
                if r.is_multiple_of(2) == accepting {
                    r
                } else {
                    r + 1
                }
            };
            let ranks: Vec<u32> = (0..sets).map(rank).collect();
            // an unmarked transition ranks after every set, accepting as the empty set does
            let hi = *ranks.iter().max()? + 1;
            let neutral = if (hi % 2 == 0) == eval(acc, &[]) {
                hi
            } else {
                hi + 1
            };
            return Some(Kind::Parity(ranks, neutral));
        }
    }
    None
}

/// The acceptance condition for a run whose marks seen infinitely often are `inf`.
fn eval(a: &Acc, inf: &[u32]) -> bool {
    match a {
        Acc::Const(b) => *b,
        Acc::Inf(n) => inf.contains(n),
        Acc::Fin(n) => !inf.contains(n),
        Acc::And(x, y) => eval(x, inf) && eval(y, inf),
        Acc::Or(x, y) => eval(x, inf) || eval(y, inf),
    }
}

/// Parses a HOA automaton whose propositions are named; the result's propositions are the
/// automaton's `AP:` names in their order.
pub fn parse(text: &str) -> Result<Dfa, HoaError> {
    let lx = lex(text)?;
    let mut p = P {
        toks: lx.toks,
        at: 0,
        depth: 0,
    };
    version(&mut p)?;
    let h = headers(&mut p)?;
    let Some(n) = h.states else {
        return p.err("no States: header");
    };
    let Some((s0, s0_at)) = h.start else {
        return p.err("no Start: header");
    };
    if s0 >= n {
        return Err(HoaError {
            line: s0_at.0,
            col: s0_at.1,
            msg: format!("start state {s0}, but States: {n}"),
        });
    }
    let aps = h.aps.unwrap_or_default();
    let Some((k, acc)) = h.acceptance else {
        return p.err("no Acceptance: header");
    };
    let kind = classify(&acc, k).ok_or_else(|| HoaError {
        line: 1,
        col: 1,
        msg: "the Acceptance: condition is none of Büchi, generalized Büchi, co-Büchi and parity with at most three priorities (e.g. Rabin or Streett); translate the formula to one of those (Spot: ltl2tgba -D, -P)".into(),
    })?;
    let letters = 1usize << aps.len();
    let table = edges(&mut p, n, k, &aps)?;
    // a file that says it is complete has an edge for every letter from every state
    if let Some((line, col)) = h.claims_complete {
        if let Some(i) = table.iter().position(|e| e.is_none()) {
            return Err(HoaError {
                line,
                col,
                msg: format!(
                    "properties: complete, but from state {} letter {} has no edge (remove `complete`, or add the \
                     edge; without it that letter rejects)",
                    i / letters,
                    letter_text((i % letters) as u64, &aps)
                ),
            });
        }
    }
    let (total, counter, next, mut priority) = transitions(&table, n, s0, letters, &kind);
    if let Kind::Parity(..) = kind {
        squeeze_parity(&mut priority)?;
    }
    let states = total * counter;
    if states > MAX_STATES {
        return p.err(format!(
            "more than {MAX_STATES} states after degeneralisation"
        ));
    }
    Ok(minimise(Dfa {
        props: aps,
        states,
        next,
        goal: vec![false; states],
        priority,
        fragment: Fragment::Parity,
    }))
}

/// The first header: `HOA: v1`.
fn version(p: &mut P) -> Result<(), HoaError> {
    match p.next() {
        Tok::Header(h) if h == "HOA" => match p.next() {
            Tok::Ident(v) if v == "v1" => {}
            _ => {
                p.at -= 1;
                return p.err("this reader knows HOA v1");
            }
        },
        _ => {
            p.at = 0;
            return p.err("a HOA file starts with `HOA: v1`");
        }
    }
    Ok(())
}

/// What the headers say.
#[derive(Default)]
struct Headers {
    states: Option<usize>,
    /// The start state and where it was written.
    start: Option<(usize, (usize, usize))>,
    aps: Option<Vec<String>>,
    acceptance: Option<(u32, Acc)>,
    /// Where `properties:` claims `complete` (checked against the edges).
    claims_complete: Option<(usize, usize)>,
}

/// The headers up to `--BODY--`.
fn headers(p: &mut P) -> Result<Headers, HoaError> {
    let Headers {
        mut states,
        mut start,
        mut aps,
        mut acceptance,
        mut claims_complete,
    } = Headers::default();
    loop {
        let (line, col) = p.here();
        match p.next() {
            Tok::Body => break,
            Tok::Header(h) => match h.as_str() {
                "States" => {
                    let n = p.int("the number of states")? as usize;
                    if n == 0 || n > MAX_STATES {
                        return p.err(format!("States: {n}: from 1 to {MAX_STATES}"));
                    }
                    states = Some(n);
                }
                "Start" => {
                    if start.is_some() {
                        return Err(HoaError { line, col, msg: "several Start: lines (several initial states): ddabs needs a deterministic automaton with one".into() });
                    }
                    let s = p.int("the start state")? as usize;
                    if *p.peek() == Tok::Sym('&') {
                        return p
                            .err("a conjunction of start states (alternation) is not supported");
                    }
                    start = Some((s, (line, col)));
                }
                "AP" => {
                    let n = p.int("the number of propositions")? as usize;
                    if n > MAX_PROPS {
                        return p.err(format!("{n} propositions, at most {MAX_PROPS}"));
                    }
                    let mut names = Vec::new();
                    for _ in 0..n {
                        match p.next() {
                            Tok::Str(s) => names.push(s),
                            _ => {
                                p.at -= 1;
                                return p.err("expected a proposition name in quotes");
                            }
                        }
                    }
                    aps = Some(names);
                }
                "Acceptance" => {
                    let k = p.int("the number of acceptance sets")? as u32;
                    if k > 64 {
                        return p.err("more than 64 acceptance sets");
                    }
                    let a = p.acc_or()?;
                    acceptance = Some((k, a));
                }
                "properties" => {
                    while matches!(
                        p.peek(),
                        Tok::Int(_) | Tok::Str(_) | Tok::Ident(_) | Tok::Sym(_)
                    ) {
                        if matches!(p.peek(), Tok::Ident(v) if v == "complete") {
                            claims_complete = Some(p.here());
                        }
                        p.at += 1;
                    }
                }
                _ => {
                    // acc-name, name, tool, controllable-AP, ...: skipped
                    while matches!(
                        p.peek(),
                        Tok::Int(_) | Tok::Str(_) | Tok::Ident(_) | Tok::Sym(_)
                    ) {
                        p.at += 1;
                    }
                }
            },
            Tok::End | Tok::Eof => return p.err("the file ends before --BODY--"),
            _ => {
                p.at -= 1;
                return p.err("expected a header (Name: ...) or --BODY--");
            }
        }
    }
    Ok(Headers {
        states,
        start,
        aps,
        acceptance,
        claims_complete,
    })
}

/// The body up to `--END--`: per state and letter, the edge that takes it (deterministic: one
/// at most).
fn edges(p: &mut P, n: usize, k: u32, aps: &[String]) -> Result<Vec<Option<Edge>>, HoaError> {
    let letters = 1usize << aps.len();
    let mut table: Vec<Option<Edge>> = vec![None; n * letters];
    let mut seen_state = vec![false; n];
    loop {
        let (line, col) = p.here();
        match p.next() {
            Tok::End => break,
            Tok::Eof => return p.err("the file ends before --END--"),
            Tok::Header(h) if h == "State" => {
                let s = p.int("a state number")? as usize;
                if s >= n {
                    return Err(HoaError {
                        line,
                        col,
                        msg: format!("state {s}, but States: {n}"),
                    });
                }
                if seen_state[s] {
                    return Err(HoaError {
                        line,
                        col,
                        msg: format!("state {s} is defined twice"),
                    });
                }
                seen_state[s] = true;
                if *p.peek() == Tok::Sym('[') && p.here().0 == line {
                    return p.err("state labels are not supported (label the edges)");
                }
                if let Tok::Str(_) = p.peek() {
                    p.at += 1;
                }
                let state_marks = marks(p, k)?;
                // edges
                while *p.peek() == Tok::Sym('[') {
                    let (el, ec) = p.here();
                    p.at += 1;
                    let label = p.label_or(aps.len())?;
                    p.sym(']')?;
                    let d = p.int("the destination state")? as usize;
                    if d >= n {
                        return p.err(format!("destination {d}, but States: {n}"));
                    }
                    if *p.peek() == Tok::Sym('&') {
                        return p.err("universal branching (& in a destination) is not supported");
                    }
                    let mut m = marks(p, k)?;
                    m.extend(&state_marks);
                    for a in 0..letters {
                        if label.eval(a as u64) {
                            let cell = &mut table[s * letters + a];
                            if let Some((_, _, (l2, c2))) = cell {
                                return Err(HoaError {
                                line: el,
                                col: ec,
                                msg: format!(
                                    "not deterministic: from state {s}, letter {} is taken by this edge and by the edge at line {l2}, column {c2}",
                                    letter_text(a as u64, aps)
                                ),
                            });
                            }
                            *cell = Some((d, m.clone(), (el, ec)));
                        }
                    }
                }
                if let Tok::Int(_) = p.peek() {
                    return p.err("implicit labels (edges without [label]) are not supported");
                }
            }
            _ => {
                p.at -= 1;
                return p.err("expected State: or --END--");
            }
        }
    }
    Ok(table)
}

/// To ddabs's automaton: state 0 is the start, a letter no edge takes goes to a sink, a
/// generalized Büchi condition degeneralised with a counter. Returns the states before the
/// counter, the counter's size, and per (state, counter, letter) the successor and priority
/// (parity ranks raw, as 100 + rank).
fn transitions(
    table: &[Option<Edge>],
    n: usize,
    s0: usize,
    letters: usize,
    kind: &Kind,
) -> (usize, usize, Vec<u32>, Vec<u8>) {
    // to ddabs's automaton: state 0 is the start; a letter no edge takes goes to a sink
    let sink = n;
    let total = n + 1;
    let order: Vec<usize> = std::iter::once(s0)
        .chain((0..n).filter(|&s| s != s0))
        .chain([sink])
        .collect();
    let mut pos = vec![0usize; total];
    for (i, &s) in order.iter().enumerate() {
        pos[s] = i;
    }
    let counter = match kind {
        Kind::Buchi(v) => v.len().max(1),
        _ => 1,
    };
    let mut next = Vec::new();
    let mut priority = Vec::new();
    for &s in &order {
        for j in 0..counter {
            for a in 0..letters {
                let (d, m) = if s == sink {
                    (sink, None)
                } else {
                    match &table[s * letters + a] {
                        Some((d, m, _)) => (*d, Some(m)),
                        None => (sink, None),
                    }
                };
                let (pr, j2) = match (kind, m) {
                    (_, None) => (1, 0),
                    (Kind::All(true), _) => (2, 0),
                    (Kind::All(false), _) => (1, 0),
                    (Kind::CoBuchi(b), Some(m)) => (if m.contains(b) { 1 } else { 2 }, 0),
                    (Kind::Buchi(v), Some(m)) => {
                        if v.is_empty() {
                            (2, 0)
                        } else {
                            let mut j2 = j;
                            let mut good = false;
                            while m.contains(&v[j2]) {
                                j2 += 1;
                                if j2 == v.len() {
                                    good = true;
                                    j2 = 0;
                                    break;
                                }
                            }
                            (if good { 2 } else { 3 }, j2)
                        }
                    }
                    // a raw rank for now (below), 100 + rank
                    (Kind::Parity(ranks, neutral), Some(m)) => (
                        (100 + m
                            .iter()
                            .map(|&c| ranks[c as usize])
                            .min()
                            .unwrap_or(*neutral))
                        .min(250) as u8,
                        0,
                    ),
                };
                next.push((pos[d] * counter + j2) as u32);
                priority.push(pr);
            }
        }
    }
    (total, counter, next, priority)
}

/// The parity ranks the transitions use, squeezed to 1, 2, 3 keeping order and parity; the
/// sink's transitions (1) are below all and odd.
fn squeeze_parity(priority: &mut [u8]) -> Result<(), HoaError> {
    // the ranks the transitions use, squeezed to 1, 2, 3 keeping order and parity; the
    // sink's transitions (1) are below all and odd
    let mut used: Vec<u8> = priority.iter().copied().filter(|&p| p >= 100).collect();
    used.sort_unstable();
    used.dedup();
    let mut value = std::collections::HashMap::new();
    let mut v = 0u8;
    for (i, &r) in used.iter().enumerate() {
        let odd = (r - 100) % 2 == 1;
        if i == 0 {
            v = if odd { 1 } else { 2 };
        } else if (r - 100) % 2 != (used[i - 1] - 100) % 2 {
            v += 1;
        }
        value.insert(r, v);
    }
    if value.values().any(|&v| v > 3) {
        return Err(HoaError {
        line: 1,
        col: 1,
        msg: "the parity condition needs more than three priorities on this automaton's transitions; ddabs solves at most three (1, 2, 3) so far".into(),
    });
    }
    for p in priority.iter_mut() {
        if *p >= 100 {
            *p = value[p];
        }
    }
    Ok(())
}

/// An edge for one letter: destination, acceptance marks, and where it was written (line, column).
type Edge = (usize, Vec<u32>, (usize, usize));

fn marks(p: &mut P, k: u32) -> Result<Vec<u32>, HoaError> {
    let mut m = Vec::new();
    if *p.peek() == Tok::Sym('{') {
        p.at += 1;
        while let Tok::Int(v) = p.peek().clone() {
            if v as u32 >= k {
                return p.err(format!("acceptance set {v}, but Acceptance: declares {k}"));
            }
            m.push(v as u32);
            p.at += 1;
        }
        p.sym('}')?;
    }
    Ok(m)
}

fn letter_text(a: u64, aps: &[String]) -> String {
    let t: Vec<String> = aps
        .iter()
        .enumerate()
        .map(|(i, n)| {
            if a >> i & 1 == 1 {
                n.clone()
            } else {
                format!("!{n}")
            }
        })
        .collect();
    format!("{{{}}}", t.join(" "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ltl;

    /// Whether two parity automata over the same propositions accept the same lasso words
    /// (every u v^ω with |u| <= 2, 1 <= |v| <= 3).
    fn same_language(a: &Dfa, b: &Dfa) {
        assert_eq!(a.props, b.props);
        let nl = 1u64 << a.props.len();
        let run = |d: &Dfa, u: &[u64], v: &[u64]| -> bool {
            let l = d.letters();
            let mut s = 0;
            for &x in u {
                s = d.step(s, x);
            }
            let mut starts = vec![s];
            let mut prios: Vec<Vec<u8>> = Vec::new();
            loop {
                let mut pr = Vec::new();
                for &x in v {
                    pr.push(d.priority[s * l + x as usize]);
                    s = d.step(s, x);
                }
                prios.push(pr);
                if let Some(i) = starts.iter().position(|&t| t == s) {
                    return prios[i..].iter().flatten().min().unwrap().is_multiple_of(2);
                }
                starts.push(s);
            }
        };
        for lu in 0..=2u32 {
            for lv in 1..=3u32 {
                for code in 0..nl.pow(lu + lv) {
                    let mut c = code;
                    let w: Vec<u64> = (0..lu + lv)
                        .map(|_| {
                            let x = c % nl;
                            c /= nl;
                            x
                        })
                        .collect();
                    let (u, v) = w.split_at(lu as usize);
                    assert_eq!(run(a, u, v), run(b, u, v), "{u:?} ({v:?})^w");
                }
            }
        }
    }

    const GF_A_GF_B: &str = r#"HOA: v1
name: "G F a & G F b"  /* as Spot's ltl2tgba -D writes it */
States: 1
Start: 0
AP: 2 "a" "b"
acc-name: generalized-Buchi 2
Acceptance: 2 Inf(0)&Inf(1)
properties: trans-labels explicit-labels trans-acc deterministic
--BODY--
State: 0
[!0&!1] 0
[0&!1] 0 {0}
[!0&1] 0 {1}
[0&1] 0 {0 1}
--END--
"#;

    #[test]
    fn generalized_buchi_equals_the_formula() {
        let d = parse(GF_A_GF_B).unwrap();
        let f = ltl::translate(&ltl::parse("G F a & G F b").unwrap()).unwrap();
        same_language(&d, &f);
    }

    #[test]
    fn state_based_buchi_co_buchi_and_parity_equal_their_formulas() {
        // G F a, state-based Büchi, no acc-name
        let buchi = r#"HOA: v1
States: 2
Start: 0
AP: 1 "a"
Acceptance: 1 Inf(0)
--BODY--
State: 0
[!0] 0
[0] 1
State: 1 {0}
[!0] 0
[0] 1
--END--"#;
        let f = ltl::translate(&ltl::parse("G F a").unwrap()).unwrap();
        same_language(&parse(buchi).unwrap(), &f);
        // F G a, co-Büchi, with a missing edge: from 1, !a goes to the rejecting sink... here
        // F G a as: state 0 waits, state 1 has seen a and stays while a
        let cobuchi = r#"HOA: v1
States: 1
Start: 0
AP: 1 "a"
acc-name: co-Buchi
Acceptance: 1 Fin(0)
--BODY--
State: 0
[0] 0
[!0] 0 {0}
--END--"#;
        let f = ltl::translate(&ltl::parse("F G a").unwrap()).unwrap();
        same_language(&parse(cobuchi).unwrap(), &f);
        // G F a & F G !b as parity min even 3, without acc-name
        let parity = r#"HOA: v1
States: 1
Start: 0
AP: 2 "a" "b"
Acceptance: 3 Inf(0) | (Fin(1) & Inf(2))
--BODY--
State: 0
[1] 0 {1}
[0&!1] 0 {2}
[!0&!1] 0
--END--"#;
        // set 0 unused; b is bad (1), a without b is good (2)
        let f = ltl::translate(&ltl::parse("G F a & F G !b").unwrap()).unwrap();
        same_language(&parse(parity).unwrap(), &f);
        // a missing edge rejects: G a as a one-state Büchi without the !a edge
        let partial = "HOA: v1\nStates: 1\nStart: 0\nAP: 1 \"a\"\nAcceptance: 1 Inf(0)\n--BODY--\nState: 0\n[0] 0 {0}\n--END--\n";
        let f = ltl::translate(&ltl::parse("G a").unwrap()).unwrap();
        same_language(&parse(partial).unwrap(), &f);
    }

    #[test]
    fn malformed_and_unsupported_automata_are_refused_with_line_and_column() {
        let base = GF_A_GF_B;
        let cases = [
            (
                base.replace("Start: 0\n", "Start: 0\nStart: 0\n"),
                "line 5, column 1: several Start: lines",
            ),
            (
                base.replace("deterministic", "deterministic complete")
                    .replace("[0&1] 0 {0 1}\n", ""),
                "line 8, column 66: properties: complete, but from state 0 letter {a b} has no edge",
            ),
            (
                base.replace("[0&1] 0 {0 1}", "[0&1] 0 {0 1}\n[0] 0"),
                "not deterministic: from state 0, letter {a !b}",
            ),
            (
                base.replace(
                    "Acceptance: 2 Inf(0)&Inf(1)",
                    "Acceptance: 2 (Fin(0) & Inf(1)) | (Fin(1) & Inf(0))",
                ),
                "none of Büchi",
            ),
            (
                base.replace("[0&1] 0 {0 1}", "[0&1] 0 & 0"),
                "universal branching",
            ),
            (
                base.replace("[0&1] 0 {0 1}", "[0&2] 0"),
                "proposition 2, but AP: declares 2",
            ),
            (
                base.replace("HOA: v1", "HOA: v2"),
                "line 1, column 6: this reader knows HOA v1",
            ),
            (base.replace("--END--", ""), "the file ends before --END--"),
            (
                base.replace("[!0&!1] 0\n", "[!0&!1] 3\n"),
                "destination 3, but States: 1",
            ),
        ];
        for (text, want) in cases {
            let e = parse(&text).unwrap_err().to_string();
            assert!(e.contains(want), "{want:?} not in {e:?}");
            assert!(e.starts_with("automaton, line "), "{e}");
        }
    }
}
