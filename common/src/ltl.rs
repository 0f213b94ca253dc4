//! LTL formulas over named propositions: the parser (errors name the position), negation normal
//! form, and the translation to deterministic automata: syntactically safe and co-safe formulas
//! by formula progression to minimal automata; conjunctions of such parts with recurrence
//! (`G F ψ`, ψ co-safe) and persistence (`F G φ`, φ Boolean) parts to a parity automaton with
//! the priorities 1, 2, 3 on its transitions (`[spec] kind = "ltl"`).
//!
//! Syntax (Spot's, mostly): `true` `false` `1` `0`, propositions `[a-z_][A-Za-z0-9_]*`, `!`,
//! `&` `&&`, `|` `||`, `->` `=>`, `<->` `<=>`, unary `X` `F` `G`, binary `U` `R` `W` `M`, and
//! parentheses. Precedence from loose to tight: `<->`, `->` (right), `|`, `&`, the binary temporal
//! operators (right), the unary ones.
//!
//! Progression: a state is the obligation still open, a positive Boolean combination (kept as a
//! set of clauses, an antichain) of the formula's temporal subformulas and literals; reading a
//! letter progresses it (`φ U ψ` becomes `ψ ∨ (φ ∧ X(φ U ψ))` evaluated now). A syntactically
//! co-safe formula holds on a word exactly when some prefix progresses it to `true`; a
//! syntactically safe one exactly when no prefix progresses it to `false`.

use std::collections::{BTreeSet, HashMap};

/// An LTL formula; propositions are indices into the parsed formula's proposition names.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Ltl {
    /// `true`.
    True,
    /// `false`.
    False,
    /// A proposition.
    Ap(usize),
    /// `!φ`.
    Not(Box<Ltl>),
    /// `φ & ψ`.
    And(Box<Ltl>, Box<Ltl>),
    /// `φ | ψ`.
    Or(Box<Ltl>, Box<Ltl>),
    /// `X φ`.
    Next(Box<Ltl>),
    /// `φ U ψ`.
    Until(Box<Ltl>, Box<Ltl>),
    /// `φ R ψ`.
    Release(Box<Ltl>, Box<Ltl>),
}

/// A parse error at a byte position of the formula (0-based; the message counts from 1).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("formula, column {}: {msg}", .pos + 1)]
pub struct ParseError {
    /// Byte offset.
    pub pos: usize,
    /// What is wrong.
    pub msg: String,
}

/// A parsed formula with its proposition names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Formula {
    /// The formula.
    pub ltl: Ltl,
    /// Proposition names, in order of first appearance.
    pub props: Vec<String>,
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Ident(String),
    Const(bool),
    Not,
    And,
    Or,
    Implies,
    Iff,
    Un(char),
    Bin(char),
    Open,
    Close,
    End,
}

fn lex(s: &str) -> Result<Vec<(Tok, usize)>, ParseError> {
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        let start = i;
        let two = |t: &str| s[i..].starts_with(t);
        let tok = if c.is_ascii_whitespace() {
            i += 1;
            continue;
        } else if two("<->") || two("<=>") {
            i += 3;
            Tok::Iff
        } else if two("->") || two("=>") {
            i += 2;
            Tok::Implies
        } else if two("&&") || two("||") {
            i += 2;
            if c == b'&' {
                Tok::And
            } else {
                Tok::Or
            }
        } else if c.is_ascii_alphanumeric() || c == b'_' {
            while i < b.len() && (b[i].is_ascii_alphanumeric() || b[i] == b'_') {
                i += 1;
            }
            match &s[start..i] {
                "true" | "1" => Tok::Const(true),
                "false" | "0" => Tok::Const(false),
                "X" | "F" | "G" => Tok::Un(c as char),
                "U" | "R" | "W" | "M" => Tok::Bin(c as char),
                w if w.as_bytes()[0].is_ascii_lowercase() || w.starts_with('_') => {
                    Tok::Ident(w.to_string())
                }
                w => {
                    return Err(ParseError {
                        pos: start,
                        msg: format!(
                            "`{w}` is neither an operator (X F G U R W M) nor a proposition (propositions start with a lower-case letter or _)"
                        ),
                    })
                }
            }
        } else {
            i += 1;
            match c {
                b'!' => Tok::Not,
                b'&' => Tok::And,
                b'|' => Tok::Or,
                b'(' => Tok::Open,
                b')' => Tok::Close,
                _ => {
                    let ch = s[start..].chars().next().unwrap_or('?');
                    return Err(ParseError {
                        pos: start,
                        msg: format!("unexpected character {ch:?}"),
                    });
                }
            }
        };
        out.push((tok, start));
    }
    out.push((Tok::End, s.len()));
    Ok(out)
}

struct Parser {
    toks: Vec<(Tok, usize)>,
    at: usize,
    props: Vec<String>,
    depth: usize,
}

/// The deepest nesting the parser follows (a formula is a user's text: no stack overflow).
pub const MAX_DEPTH: usize = 256;

impl Parser {
    fn peek(&self) -> &Tok {
        &self.toks[self.at].0
    }

    fn pos(&self) -> usize {
        self.toks[self.at].1
    }

    fn err<T>(&self, msg: impl Into<String>) -> Result<T, ParseError> {
        Err(ParseError {
            pos: self.pos(),
            msg: msg.into(),
        })
    }

    fn enter(&mut self) -> Result<(), ParseError> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return self.err(format!("nested more than {MAX_DEPTH} deep"));
        }
        Ok(())
    }

    fn iff(&mut self) -> Result<Ltl, ParseError> {
        self.enter()?;
        let mut l = self.implies()?;
        while *self.peek() == Tok::Iff {
            self.at += 1;
            let r = self.implies()?;
            l = Ltl::Or(
                Box::new(and(l.clone(), r.clone())),
                Box::new(and(not(l), not(r))),
            );
        }
        self.depth -= 1;
        Ok(l)
    }

    fn implies(&mut self) -> Result<Ltl, ParseError> {
        self.enter()?;
        let l = self.or()?;
        let out = if *self.peek() == Tok::Implies {
            self.at += 1;
            let r = self.implies()?;
            Ltl::Or(Box::new(not(l)), Box::new(r))
        } else {
            l
        };
        self.depth -= 1;
        Ok(out)
    }

    fn or(&mut self) -> Result<Ltl, ParseError> {
        let mut l = self.and()?;
        while *self.peek() == Tok::Or {
            self.at += 1;
            l = Ltl::Or(Box::new(l), Box::new(self.and()?));
        }
        Ok(l)
    }

    fn and(&mut self) -> Result<Ltl, ParseError> {
        let mut l = self.binary()?;
        while *self.peek() == Tok::And {
            self.at += 1;
            l = and(l, self.binary()?);
        }
        Ok(l)
    }

    fn binary(&mut self) -> Result<Ltl, ParseError> {
        self.enter()?;
        let l = self.unary()?;
        let out = if let Tok::Bin(op) = *self.peek() {
            self.at += 1;
            let r = self.binary()?;
            let (l, r) = (Box::new(l), Box::new(r));
            match op {
                'U' => Ltl::Until(l, r),
                'R' => Ltl::Release(l, r),
                // a W b = b R (a | b); a M b = b U (a & b)
                'W' => Ltl::Release(r.clone(), Box::new(Ltl::Or(l, r))),
                _ => Ltl::Until(r.clone(), Box::new(Ltl::And(l, r))),
            }
        } else {
            l
        };
        self.depth -= 1;
        Ok(out)
    }

    fn unary(&mut self) -> Result<Ltl, ParseError> {
        self.enter()?;
        let t = self.peek().clone();
        let out = match t {
            Tok::Not => {
                self.at += 1;
                not(self.unary()?)
            }
            Tok::Un(op) => {
                self.at += 1;
                let f = Box::new(self.unary()?);
                match op {
                    'X' => Ltl::Next(f),
                    'F' => Ltl::Until(Box::new(Ltl::True), f),
                    _ => Ltl::Release(Box::new(Ltl::False), f),
                }
            }
            Tok::Const(b) => {
                self.at += 1;
                if b {
                    Ltl::True
                } else {
                    Ltl::False
                }
            }
            Tok::Ident(name) => {
                self.at += 1;
                let i = match self.props.iter().position(|p| *p == name) {
                    Some(i) => i,
                    None => {
                        self.props.push(name);
                        self.props.len() - 1
                    }
                };
                Ltl::Ap(i)
            }
            Tok::Open => {
                let open = self.pos();
                self.at += 1;
                let f = self.iff()?;
                if *self.peek() != Tok::Close {
                    return Err(ParseError {
                        pos: self.pos(),
                        msg: format!("expected `)` to close the `(` at column {}", open + 1),
                    });
                }
                self.at += 1;
                f
            }
            Tok::End => return self.err("the formula ends where an operand is expected"),
            other => return self.err(format!("expected an operand, found {}", describe(&other))),
        };
        self.depth -= 1;
        Ok(out)
    }
}

fn describe(t: &Tok) -> String {
    match t {
        Tok::Ident(s) => format!("`{s}`"),
        Tok::Const(b) => format!("`{b}`"),
        Tok::Not => "`!`".into(),
        Tok::And => "`&`".into(),
        Tok::Or => "`|`".into(),
        Tok::Implies => "`->`".into(),
        Tok::Iff => "`<->`".into(),
        Tok::Un(c) | Tok::Bin(c) => format!("`{c}`"),
        Tok::Open => "`(`".into(),
        Tok::Close => "`)`".into(),
        Tok::End => "the end".into(),
    }
}

fn not(f: Ltl) -> Ltl {
    Ltl::Not(Box::new(f))
}

fn and(a: Ltl, b: Ltl) -> Ltl {
    Ltl::And(Box::new(a), Box::new(b))
}

/// Parses a formula.
pub fn parse(text: &str) -> Result<Formula, ParseError> {
    let mut p = Parser {
        toks: lex(text)?,
        at: 0,
        props: Vec::new(),
        depth: 0,
    };
    let ltl = p.iff()?;
    if *p.peek() != Tok::End {
        return p.err(format!(
            "expected an operator or the end, found {}",
            describe(p.peek())
        ));
    }
    Ok(Formula {
        ltl,
        props: p.props,
    })
}

impl Ltl {
    /// Negation normal form: negations on propositions only.
    pub fn nnf(&self) -> Ltl {
        self.nnf_of(false)
    }

    fn nnf_of(&self, neg: bool) -> Ltl {
        use Ltl::*;
        let b = |f: &Ltl, n: bool| Box::new(f.nnf_of(n));
        match (self, neg) {
            (True, false) | (False, true) => True,
            (True, true) | (False, false) => False,
            (Ap(i), false) => Ap(*i),
            (Ap(i), true) => Not(Box::new(Ap(*i))),
            (Not(f), n) => f.nnf_of(!n),
            (And(a, c), false) | (Or(a, c), true) => And(b(a, neg), b(c, neg)),
            (Or(a, c), false) | (And(a, c), true) => Or(b(a, neg), b(c, neg)),
            (Next(f), n) => Next(b(f, n)),
            (Until(a, c), false) | (Release(a, c), true) => Until(b(a, neg), b(c, neg)),
            (Release(a, c), false) | (Until(a, c), true) => Release(b(a, neg), b(c, neg)),
        }
    }

    /// Whether this (NNF) formula is syntactically co-safe: no `R` (so no `G`).
    pub fn is_cosafe(&self) -> bool {
        use Ltl::*;
        match self {
            True | False | Ap(_) | Not(_) => true,
            And(a, b) | Or(a, b) | Until(a, b) => a.is_cosafe() && b.is_cosafe(),
            Next(a) => a.is_cosafe(),
            Release(..) => false,
        }
    }

    /// Whether this (NNF) formula is syntactically safe: no `U` (so no `F`).
    pub fn is_safe(&self) -> bool {
        use Ltl::*;
        match self {
            True | False | Ap(_) | Not(_) => true,
            And(a, b) | Or(a, b) | Release(a, b) => a.is_safe() && b.is_safe(),
            Next(a) => a.is_safe(),
            Until(..) => false,
        }
    }

    /// Whether the formula is a Boolean combination of propositions.
    pub fn is_boolean(&self) -> bool {
        use Ltl::*;
        match self {
            True | False | Ap(_) => true,
            Not(a) => a.is_boolean(),
            And(a, b) | Or(a, b) => a.is_boolean() && b.is_boolean(),
            _ => false,
        }
    }

    /// The truth of a Boolean formula under a letter (bit i: proposition i holds).
    pub fn eval(&self, letter: u64) -> bool {
        use Ltl::*;
        match self {
            True => true,
            False => false,
            Ap(i) => letter >> i & 1 == 1,
            Not(a) => !a.eval(letter),
            And(a, b) => a.eval(letter) && b.eval(letter),
            Or(a, b) => a.eval(letter) || b.eval(letter),
            _ => panic!("eval of a temporal formula"),
        }
    }
}

/// Which fragment a deterministic automaton was built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fragment {
    /// Syntactic co-safety: the word must reach an accepting state (a good prefix).
    CoSafety,
    /// Syntactic safety: the word must never reach the rejecting sink (no bad prefix).
    Safety,
    /// A conjunction of safe and co-safe parts with recurrence (`G F ψ`, ψ co-safe) and
    /// persistence (`F G φ`, φ Boolean) parts: a parity condition on the transitions, min-even
    /// over the priorities 1 (bad: may occur only finitely often), 2 (good: must occur infinitely
    /// often) and 3 (neither).
    Parity,
}

/// A complete deterministic automaton over the letters `0 .. 2^props`.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Dfa {
    /// Propositions (bit i of a letter is proposition i).
    pub props: Vec<String>,
    /// States; state 0 is the start.
    pub states: usize,
    /// `next[s * letters + letter]`.
    pub next: Vec<u32>,
    /// Co-safety: the accepting (absorbing `true`) states; safety: the rejecting (`false`) ones;
    /// parity: none.
    pub goal: Vec<bool>,
    /// The priority of each transition, `priority[s * letters + letter]` (parity; for the other
    /// fragments their parity view: 1 into a non-accepting (co-safety) or the rejecting (safety)
    /// state, 2 otherwise).
    pub priority: Vec<u8>,
    /// The fragment.
    pub fragment: Fragment,
}

impl Dfa {
    /// Number of letters.
    pub fn letters(&self) -> usize {
        1 << self.props.len()
    }

    /// The live states: neither accepting nor rejecting, and (co-safety) able to reach an
    /// accepting one. A controller needs memory when more than one state is live.
    pub fn live(&self) -> Vec<bool> {
        if self.fragment == Fragment::Parity {
            return vec![true; self.states];
        }
        let l = self.letters();
        let mut live: Vec<bool> = self.goal.iter().map(|&g| !g).collect();
        if self.fragment == Fragment::CoSafety {
            let mut reach = self.goal.clone();
            loop {
                let mut changed = false;
                for s in 0..self.states {
                    if !reach[s] && (0..l).any(|a| reach[self.next[s * l + a] as usize]) {
                        reach[s] = true;
                        changed = true;
                    }
                }
                if !changed {
                    break;
                }
            }
            for s in 0..self.states {
                live[s] &= reach[s];
            }
        }
        live
    }

    /// The states from which every word is accepted whatever comes (parity: every transition
    /// from them stays among them with priority 2): reaching one meets the specification, as
    /// reaching the target does in a reach game, and the controller needs to do nothing more.
    pub fn accepts_all(&self) -> Vec<bool> {
        let l = self.letters();
        let mut s: Vec<bool> = match self.fragment {
            Fragment::CoSafety => return self.goal.clone(),
            Fragment::Safety => return vec![false; self.states],
            Fragment::Parity => vec![true; self.states],
        };
        loop {
            let mut changed = false;
            for q in 0..self.states {
                if s[q]
                    && (0..l)
                        .any(|a| self.priority[q * l + a] != 2 || !s[self.next[q * l + a] as usize])
                {
                    s[q] = false;
                    changed = true;
                }
            }
            if !changed {
                return s;
            }
        }
    }

    /// The states from which the specification is broken for good: the rejecting one
    /// (safety) or a non-accepting one that cannot reach acceptance (co-safety); none for parity.
    pub fn rejecting(&self) -> Vec<bool> {
        match self.fragment {
            Fragment::Safety => self.goal.clone(),
            Fragment::CoSafety => {
                let live = self.live();
                (0..self.states)
                    .map(|q| !live[q] && !self.goal[q])
                    .collect()
            }
            Fragment::Parity => vec![false; self.states],
        }
    }

    /// The successor of state `s` under `letter`.
    pub fn step(&self, s: usize, letter: u64) -> usize {
        self.next[s * self.letters() + letter as usize] as usize
    }
}

/// Errors of the translation.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TranslateError {
    /// The formula is outside the fragments translated here.
    #[error("{0}")]
    Unsupported(String),
    /// Too many propositions or states.
    #[error("{0}")]
    TooLarge(String),
}

/// The most propositions a formula may have (letters are bitsets over them).
pub const MAX_PROPS: usize = 12;

/// The most automaton states progression may build before giving up.
pub const MAX_STATES: usize = 100_000;

/// A positive Boolean combination of closure elements in disjunctive normal form: an antichain
/// of clauses (sets of element indices). `{}` is false, `{{}}` is true.
type Obligation = BTreeSet<BTreeSet<usize>>;

struct Closure {
    elems: Vec<Ltl>,
    index: HashMap<Ltl, usize>,
}

impl Closure {
    fn id(&mut self, f: &Ltl) -> usize {
        if let Some(&i) = self.index.get(f) {
            return i;
        }
        self.elems.push(f.clone());
        self.index.insert(f.clone(), self.elems.len() - 1);
        self.elems.len() - 1
    }

    /// The obligation of an NNF formula (Boolean structure into DNF, the rest as elements).
    fn of(&mut self, f: &Ltl) -> Obligation {
        match f {
            Ltl::True => BTreeSet::from([BTreeSet::new()]),
            Ltl::False => BTreeSet::new(),
            Ltl::And(a, b) => conj(&self.of(a), &self.of(b)),
            Ltl::Or(a, b) => disj(&self.of(a), &self.of(b)),
            other => BTreeSet::from([BTreeSet::from([self.id(other)])]),
        }
    }

    /// What element `e` obliges after reading `letter`.
    fn progress(&mut self, e: usize, letter: u64) -> Obligation {
        let f = self.elems[e].clone();
        let t = || BTreeSet::from([BTreeSet::new()]);
        match &f {
            Ltl::Ap(i) => {
                if letter >> i & 1 == 1 {
                    t()
                } else {
                    BTreeSet::new()
                }
            }
            Ltl::Not(a) => match **a {
                Ltl::Ap(i) if letter >> i & 1 == 0 => t(),
                _ => BTreeSet::new(),
            },
            Ltl::Next(a) => self.of(a),
            Ltl::Until(a, b) => {
                let pb = self.progress_formula(b, letter);
                let pa = self.progress_formula(a, letter);
                let me = BTreeSet::from([BTreeSet::from([e])]);
                disj(&pb, &conj(&pa, &me))
            }
            Ltl::Release(a, b) => {
                let pb = self.progress_formula(b, letter);
                let pa = self.progress_formula(a, letter);
                let me = BTreeSet::from([BTreeSet::from([e])]);
                conj(&pb, &disj(&pa, &me))
            }
            _ => unreachable!("And, Or, True, False are not elements"),
        }
    }

    fn progress_formula(&mut self, f: &Ltl, letter: u64) -> Obligation {
        let o = self.of(f);
        self.progress_obligation(&o, letter)
    }

    fn progress_obligation(&mut self, o: &Obligation, letter: u64) -> Obligation {
        let mut out = Obligation::new();
        for clause in o {
            let mut c = BTreeSet::from([BTreeSet::new()]);
            for &e in clause {
                c = conj(&c, &self.progress(e, letter));
                if c.is_empty() {
                    break;
                }
            }
            out = disj(&out, &c);
        }
        out
    }
}

fn minimal(mut o: Obligation) -> Obligation {
    let all: Vec<BTreeSet<usize>> = o.iter().cloned().collect();
    o.retain(|c| !all.iter().any(|d| d != c && d.is_subset(c)));
    o
}

fn conj(a: &Obligation, b: &Obligation) -> Obligation {
    let mut out = Obligation::new();
    for x in a {
        for y in b {
            out.insert(x.union(y).copied().collect());
        }
    }
    minimal(out)
}

fn disj(a: &Obligation, b: &Obligation) -> Obligation {
    minimal(a.union(b).cloned().collect())
}

/// Translates a syntactically co-safe or safe formula (after negation normal form) to its minimal
/// deterministic automaton.
pub fn translate(f: &Formula) -> Result<Dfa, TranslateError> {
    if f.props.len() > MAX_PROPS {
        return Err(TranslateError::TooLarge(format!(
            "{} propositions, at most {MAX_PROPS}",
            f.props.len()
        )));
    }
    let nnf = f.ltl.nnf();
    let fragment = if nnf.is_cosafe() {
        Fragment::CoSafety
    } else if nnf.is_safe() {
        Fragment::Safety
    } else {
        return parity(f, &nnf);
    };
    progression(f, &nnf, fragment)
}

/// The progression automaton of a co-safe or safe NNF formula.
fn progression(f: &Formula, nnf: &Ltl, fragment: Fragment) -> Result<Dfa, TranslateError> {
    let letters = 1u64 << f.props.len();
    let mut cl = Closure {
        elems: Vec::new(),
        index: HashMap::new(),
    };
    let start = cl.of(nnf);
    let mut ids: HashMap<Obligation, usize> = HashMap::from([(start.clone(), 0)]);
    let mut states = vec![start];
    let mut next = Vec::new();
    let mut s = 0;
    while s < states.len() {
        let o = states[s].clone();
        for l in 0..letters {
            let p = cl.progress_obligation(&o, l);
            let id = match ids.get(&p) {
                Some(&i) => i,
                None => {
                    if states.len() >= MAX_STATES {
                        return Err(TranslateError::TooLarge(format!(
                            "more than {MAX_STATES} automaton states"
                        )));
                    }
                    states.push(p.clone());
                    ids.insert(p, states.len() - 1);
                    states.len() - 1
                }
            };
            next.push(id as u32);
        }
        s += 1;
    }
    let goal: Vec<bool> = states
        .iter()
        .map(|o| match fragment {
            Fragment::CoSafety => o.contains(&BTreeSet::new()),
            _ => o.is_empty(),
        })
        .collect();
    let priority = next
        .iter()
        .map(|&t| match (fragment, goal[t as usize]) {
            (Fragment::CoSafety, true) | (Fragment::Safety, false) => 2,
            _ => 1,
        })
        .collect();
    Ok(minimise(Dfa {
        props: f.props.clone(),
        states: states.len(),
        next,
        goal,
        priority,
        fragment,
    }))
}

fn conjuncts(f: &Ltl, out: &mut Vec<Ltl>) {
    match f {
        Ltl::And(a, b) => {
            conjuncts(a, out);
            conjuncts(b, out);
        }
        other => out.push(other.clone()),
    }
}

fn and_all(parts: &[Ltl]) -> Ltl {
    parts
        .iter()
        .cloned()
        .reduce(|a, b| Ltl::And(Box::new(a), Box::new(b)))
        .unwrap_or(Ltl::True)
}

/// A conjunction of safe, co-safe, `G F ψ` (ψ co-safe) and `F G φ` (φ Boolean) parts as one
/// deterministic parity automaton: the product of the safe part's automaton (its rejection is
/// bad for ever), the co-safe part's (bad until it accepts), one `F ψ` automaton per recurrence
/// part (reset to its start when it accepts: a visit) with a round-robin counter over them (a
/// transition that completes the round is good), and `φ` (a letter that breaks it is bad).
fn parity(f: &Formula, nnf: &Ltl) -> Result<Dfa, TranslateError> {
    let mut parts = Vec::new();
    conjuncts(nnf, &mut parts);
    let (mut safe, mut cosafe, mut rec, mut pers) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for p in parts {
        match &p {
            _ if p.is_safe() => safe.push(p),
            _ if p.is_cosafe() => cosafe.push(p),
            // G F ψ = false R (true U ψ)
            Ltl::Release(a, b) if **a == Ltl::False => match &**b {
                Ltl::Until(t, psi) if **t == Ltl::True && psi.is_cosafe() => {
                    rec.push(Ltl::Until(Box::new(Ltl::True), psi.clone()))
                }
                _ => return Err(unsupported()),
            },
            // F G φ = true U (false R φ)
            Ltl::Until(t, b) if **t == Ltl::True => match &**b {
                Ltl::Release(fa, phi) if **fa == Ltl::False && phi.is_boolean() => {
                    pers.push((**phi).clone())
                }
                _ => return Err(unsupported()),
            },
            _ => return Err(unsupported()),
        }
    }
    let sub = |l: Ltl, fr: Fragment| {
        progression(
            &Formula {
                ltl: l.clone(),
                props: f.props.clone(),
            },
            &l,
            fr,
        )
    };
    let s_dfa = if safe.is_empty() {
        None
    } else {
        Some(sub(and_all(&safe), Fragment::Safety)?)
    };
    let c_dfa = if cosafe.is_empty() {
        None
    } else {
        Some(sub(and_all(&cosafe), Fragment::CoSafety)?)
    };
    let r_dfas = rec
        .into_iter()
        .map(|r| sub(r, Fragment::CoSafety))
        .collect::<Result<Vec<_>, _>>()?;
    let phi = and_all(&pers);
    let letters = 1u64 << f.props.len();
    // a state: (safe state, co-safe state, recurrence states..., counter)
    let start: Vec<u32> = std::iter::repeat_n(0, 2 + r_dfas.len() + 1).collect();
    let mut ids: HashMap<Vec<u32>, usize> = HashMap::from([(start.clone(), 0)]);
    let mut states = vec![start];
    let (mut next, mut priority) = (Vec::new(), Vec::new());
    let k = r_dfas.len();
    let mut s = 0;
    while s < states.len() {
        let cur = states[s].clone();
        for a in 0..letters {
            let mut t = cur.clone();
            let mut bad = false;
            if let Some(d) = &s_dfa {
                t[0] = d.step(cur[0] as usize, a) as u32;
                bad |= d.goal[t[0] as usize];
            }
            if let Some(d) = &c_dfa {
                t[1] = d.step(cur[1] as usize, a) as u32;
                bad |= !d.goal[t[1] as usize];
            }
            bad |= !phi.eval(a);
            let mut visited = vec![false; k];
            for (i, d) in r_dfas.iter().enumerate() {
                let q = d.step(cur[2 + i] as usize, a);
                visited[i] = d.goal[q];
                t[2 + i] = if d.goal[q] { 0 } else { q as u32 };
            }
            let mut good = k == 0;
            if k > 0 {
                let mut j = cur[2 + k] as usize;
                while visited[j] {
                    j += 1;
                    if j == k {
                        good = true;
                        j = 0;
                        break;
                    }
                }
                t[2 + k] = j as u32;
            }
            let id = match ids.get(&t) {
                Some(&i) => i,
                None => {
                    if states.len() >= MAX_STATES {
                        return Err(TranslateError::TooLarge(format!(
                            "more than {MAX_STATES} automaton states"
                        )));
                    }
                    states.push(t.clone());
                    ids.insert(t, states.len() - 1);
                    states.len() - 1
                }
            };
            next.push(id as u32);
            priority.push(if bad {
                1
            } else if good {
                2
            } else {
                3
            });
        }
        s += 1;
    }
    Ok(minimise(Dfa {
        props: f.props.clone(),
        states: states.len(),
        next,
        goal: vec![false; states.len()],
        priority,
        fragment: Fragment::Parity,
    }))
}

fn unsupported() -> TranslateError {
    TranslateError::Unsupported(
        "the formula is not a conjunction of safe parts (G, R, W, X), co-safe parts (F, U, M, X), recurrence parts G F ψ (ψ co-safe) and persistence parts F G φ (φ Boolean), after pushing negations inward".into(),
    )
}

/// Moore's partition refinement; the start state stays 0, the others in order of first
/// reach (breadth first), so equal languages give equal automata.
pub fn minimise(d: Dfa) -> Dfa {
    let l = d.letters();
    let mut class: Vec<usize> = d.goal.iter().map(|&g| g as usize).collect();
    loop {
        let mut sig: HashMap<(usize, Vec<(usize, u8)>), usize> = HashMap::new();
        let mut new = vec![0; d.states];
        for s in 0..d.states {
            let key = (
                class[s],
                (0..l)
                    .map(|a| (class[d.next[s * l + a] as usize], d.priority[s * l + a]))
                    .collect(),
            );
            let n = sig.len();
            new[s] = *sig.entry(key).or_insert(n);
        }
        let changed = sig.len() != class.iter().collect::<BTreeSet<_>>().len();
        class = new;
        if !changed {
            break;
        }
    }
    // renumber by breadth-first order from the start
    let mut order: HashMap<usize, usize> = HashMap::new();
    let mut queue = std::collections::VecDeque::from([0usize]);
    let mut rep = Vec::new();
    order.insert(class[0], 0);
    rep.push(0);
    while let Some(s) = queue.pop_front() {
        for a in 0..l {
            let t = d.next[s * l + a] as usize;
            if let std::collections::hash_map::Entry::Vacant(e) = order.entry(class[t]) {
                e.insert(rep.len());
                rep.push(t);
                queue.push_back(t);
            }
        }
    }
    let n = rep.len();
    let mut next = Vec::with_capacity(n * l);
    let mut priority = Vec::with_capacity(n * l);
    for &s in &rep {
        for a in 0..l {
            next.push(order[&class[d.next[s * l + a] as usize]] as u32);
            priority.push(d.priority[s * l + a]);
        }
    }
    Dfa {
        props: d.props,
        states: n,
        next,
        goal: rep.iter().map(|&s| d.goal[s]).collect(),
        priority,
        fragment: d.fragment,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Independent semantics on an ultimately periodic word `u v^ω` (positions 0 .. |u|+|v|,
    /// the last looping back to |u|): the set of positions where each subformula holds, by
    /// fixed points for U (least) and R (greatest).
    fn holds(f: &Ltl, u: &[u64], v: &[u64]) -> Vec<bool> {
        let n = u.len() + v.len();
        let letter = |i: usize| if i < u.len() { u[i] } else { v[i - u.len()] };
        let succ = |i: usize| if i + 1 < n { i + 1 } else { u.len() };
        match f {
            Ltl::True => vec![true; n],
            Ltl::False => vec![false; n],
            Ltl::Ap(p) => (0..n).map(|i| letter(i) >> p & 1 == 1).collect(),
            Ltl::Not(a) => holds(a, u, v).into_iter().map(|b| !b).collect(),
            Ltl::And(a, b) => {
                let (x, y) = (holds(a, u, v), holds(b, u, v));
                (0..n).map(|i| x[i] && y[i]).collect()
            }
            Ltl::Or(a, b) => {
                let (x, y) = (holds(a, u, v), holds(b, u, v));
                (0..n).map(|i| x[i] || y[i]).collect()
            }
            Ltl::Next(a) => {
                let x = holds(a, u, v);
                (0..n).map(|i| x[succ(i)]).collect()
            }
            Ltl::Until(a, b) => {
                let (x, y) = (holds(a, u, v), holds(b, u, v));
                let mut z = vec![false; n];
                for _ in 0..=n {
                    z = (0..n).map(|i| y[i] || (x[i] && z[succ(i)])).collect();
                }
                z
            }
            Ltl::Release(a, b) => {
                let (x, y) = (holds(a, u, v), holds(b, u, v));
                let mut z = vec![true; n];
                for _ in 0..=n {
                    z = (0..n).map(|i| y[i] && (x[i] || z[succ(i)])).collect();
                }
                z
            }
        }
    }

    /// Whether the automaton accepts `u v^ω`: co-safety, some prefix reaches a goal state;
    /// safety, none does; and, for every fragment, the parity view: the smallest priority on
    /// the run's cycle is even (the two must agree).
    fn accepts(d: &Dfa, u: &[u64], v: &[u64]) -> bool {
        let l = d.letters();
        let mut s = 0;
        let mut reached = d.goal[s];
        for &a in u {
            s = d.step(s, a);
            reached |= d.goal[s];
        }
        // follow v until the state at its start repeats; the cycle's priorities decide
        let mut starts = vec![s];
        let mut prios: Vec<Vec<u8>> = Vec::new();
        loop {
            let mut p = Vec::new();
            for &a in v {
                p.push(d.priority[s * l + a as usize]);
                s = d.step(s, a);
                reached |= d.goal[s];
            }
            prios.push(p);
            if let Some(i) = starts.iter().position(|&t| t == s) {
                let min = prios[i..].iter().flatten().min().copied().unwrap();
                let parity = min % 2 == 0;
                match d.fragment {
                    Fragment::CoSafety => assert_eq!(parity, reached),
                    Fragment::Safety => assert_eq!(parity, !reached),
                    Fragment::Parity => {}
                }
                return parity;
            }
            starts.push(s);
        }
    }

    fn draw(rng: &mut u64, k: u64) -> u64 {
        *rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*rng >> 33) % k
    }

    fn random_formula(rng: &mut u64, depth: usize, props: usize) -> String {
        if depth == 0 {
            return ["a", "b", "true", "!a", "!b"][draw(rng, 5) as usize]
                .replace('b', if props == 1 { "a" } else { "b" });
        }
        let k = draw(rng, 8);
        let (x, y) = (
            random_formula(rng, depth - 1, props),
            random_formula(rng, depth - 1, props),
        );
        match k {
            0 => format!("({x} & {y})"),
            1 => format!("({x} | {y})"),
            2 => format!("X {x}"),
            3 => format!("F {x}"),
            4 => format!("G {x}"),
            5 => format!("({x} U {y})"),
            6 => format!("({x} R {y})"),
            _ => format!("!{x}"),
        }
    }

    #[test]
    fn progression_automata_agree_with_the_lasso_semantics() {
        let mut rng = 7u64;
        let (mut checked, mut cosafe, mut safe, mut par) = (0, 0, 0, 0);
        for _ in 0..400 {
            let text = random_formula(&mut rng, 3, 2);
            let f = parse(&text).unwrap();
            let Ok(d) = translate(&f) else { continue };
            match d.fragment {
                Fragment::CoSafety => cosafe += 1,
                Fragment::Safety => safe += 1,
                Fragment::Parity => par += 1,
            }
            let nl = 1u64 << f.props.len();
            // every lasso with |u| <= 2, 1 <= |v| <= 2
            for lu in 0..=2u32 {
                for lv in 1..=2u32 {
                    for code in 0..nl.pow(lu + lv) {
                        let mut c = code;
                        let mut word = Vec::new();
                        for _ in 0..lu + lv {
                            word.push(c % nl);
                            c /= nl;
                        }
                        let (u, v) = word.split_at(lu as usize);
                        let want = holds(&f.ltl, u, v)[0];
                        assert_eq!(accepts(&d, u, v), want, "{text} on {u:?} ({v:?})^w");
                        checked += 1;
                    }
                }
            }
        }
        assert!(
            cosafe > 50 && safe > 50 && par > 20,
            "{cosafe} co-safe, {safe} safe, {par} parity formulas"
        );
        assert!(checked > 10_000);
    }

    #[test]
    fn minimal_automata_of_known_formulas() {
        let d = translate(&parse("F a").unwrap()).unwrap();
        assert_eq!((d.states, d.fragment), (2, Fragment::CoSafety));
        // visit a, then b, never c: start, after a, done, failed
        let d = translate(&parse("!c U (a & !c & (!c U (b & !c)))").unwrap()).unwrap();
        assert_eq!(d.states, 4);
        // start and "a seen" are live; done and failed are not
        assert_eq!(d.live().iter().filter(|&&l| l).count(), 2);
        assert!(d.live()[0]);
        let d = translate(&parse("G !c").unwrap()).unwrap();
        assert_eq!((d.states, d.fragment), (2, Fragment::Safety));
        assert_eq!(d.live(), [true, false]);
        // reach-avoid: start, accept, failed; one live state (no memory needed)
        let d = translate(&parse("!avoid U target").unwrap()).unwrap();
        assert_eq!(d.live().iter().filter(|&&l| l).count(), 1);
        // equivalent formulas give the same automaton
        let a = translate(&parse("F (a & F b)").unwrap()).unwrap();
        let b = translate(&parse("F (a & X F b) | F (a & b)").unwrap()).unwrap();
        assert_eq!(a.states, b.states);
        assert_eq!(a.next, b.next);
        let r = translate(&parse("G F a").unwrap()).unwrap();
        assert_eq!((r.fragment, r.states), (Fragment::Parity, 1));
        let r = translate(&parse("F (G a | G b)").unwrap());
        assert!(matches!(r, Err(TranslateError::Unsupported(_))), "{r:?}");
    }

    #[test]
    fn parse_errors_name_the_column() {
        let cases = [
            ("a &", 4, "ends where an operand is expected"),
            ("(a | b", 7, "expected `)` to close the `(` at column 1"),
            ("a b", 3, "expected an operator or the end, found `b`"),
            ("G Obstacle", 3, "`Obstacle` is neither an operator"),
            ("a # b", 3, "unexpected character '#'"),
            ("a U & b", 5, "expected an operand, found `&`"),
        ];
        for (text, col, msg) in cases {
            let e = parse(text).unwrap_err();
            assert_eq!(e.pos + 1, col, "{text}: {e}");
            assert!(e.to_string().contains(msg), "{text}: {e}");
            assert!(e
                .to_string()
                .starts_with(&format!("formula, column {col}:")));
        }
        let deep = "(".repeat(1000) + "a" + &")".repeat(1000);
        assert!(parse(&deep).unwrap_err().msg.contains("nested more than"));
    }

    #[test]
    fn precedence_and_sugar() {
        let f = parse("G !obstacle & F (a & F b)").unwrap();
        assert_eq!(f.props, ["obstacle", "a", "b"]);
        assert!(matches!(f.ltl, Ltl::And(..)));
        // -> is right associative and looser than |
        let f = parse("a -> b -> c | a").unwrap();
        let g = parse("a -> (b -> (c | a))").unwrap();
        assert_eq!(f, g);
        // U binds tighter than &
        assert_eq!(parse("a & b U c").unwrap(), parse("a & (b U c)").unwrap());
        // W and M
        let w = parse("a W b").unwrap().ltl.nnf();
        assert!(w.is_safe() && !w.is_cosafe());
        let m = parse("a M b").unwrap().ltl.nnf();
        assert!(m.is_cosafe() && !m.is_safe());
    }
}
