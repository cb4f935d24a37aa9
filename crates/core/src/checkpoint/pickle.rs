//! A small, panic-free pickle virtual machine (protocols 1–5, the opcodes `torch.save` and the
//! usual training scripts emit).
//!
//! Objects live in an arena and refer to each other by index, so
//! - the memo shares objects instead of cloning them (an entry repeated through `BINGET` is the
//!   *same* object, which is how aliased tensors are recognised),
//! - memory stays linear in the input (every opcode creates at most one object, every length is
//!   checked against the remaining input before allocating),
//! - dropping deeply nested or cyclic structures cannot overflow the stack.
//!
//! Nothing is executed: `GLOBAL` only records the name, `REDUCE`/`NEWOBJ` record the call. The
//! only calls interpreted are the ones that build dicts (`collections.OrderedDict` and friends),
//! so `SETITEMS` can fill them.

use std::collections::HashMap;

/// Index of an object in [`Pickle::objs`].
pub(crate) type Id = usize;

/// One unpickled object.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Obj {
    None,
    Bool(bool),
    Int(i64),
    /// An integer that does not fit in `i64` (its value is never needed).
    BigInt,
    Float(f64),
    Str(String),
    /// A bytes or bytearray object (the contents are never needed).
    Bytes,
    /// A `GLOBAL` reference `module.name`.
    Global {
        module: String,
        name: String,
    },
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    /// A set or frozenset (the contents are never needed).
    Set,
    /// `callable(*args)`, recorded, not executed.
    Call {
        callable: Id,
        args: Id,
    },
    /// A persistent reference (torch: a storage record).
    PersId(Id),
}

/// The result of unpickling: the object arena and the root object.
#[derive(Debug)]
pub(crate) struct Pickle {
    pub objs: Vec<Obj>,
    pub root: Id,
}

impl Pickle {
    /// Parses a whole pickle. Errors are one line naming the opcode and byte offset.
    pub fn parse(data: &[u8]) -> Result<Self, String> {
        Vm::new(data).run()
    }

    /// The object with this id.
    pub fn get(&self, id: Id) -> &Obj {
        &self.objs[id]
    }

    /// The string at `id`, if it is one.
    pub fn str(&self, id: Id) -> Option<&str> {
        match self.get(id) {
            Obj::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The integer at `id`, if it is one.
    pub fn int(&self, id: Id) -> Option<i64> {
        match self.get(id) {
            Obj::Int(i) => Some(*i),
            _ => None,
        }
    }

    /// The tuple items at `id`, if it is a tuple.
    pub fn tuple(&self, id: Id) -> Option<&[Id]> {
        match self.get(id) {
            Obj::Tuple(items) => Some(items),
            _ => None,
        }
    }

    /// `(module, name)` of the global at `id`, if it is one.
    pub fn global(&self, id: Id) -> Option<(&str, &str)> {
        match self.get(id) {
            Obj::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    /// A short description of the object at `id` for messages ("int 12345", "`torch.Size`").
    pub fn describe(&self, id: Id) -> String {
        match self.get(id) {
            Obj::None => "None".into(),
            Obj::Bool(b) => format!("bool {}", if *b { "True" } else { "False" }),
            Obj::Int(i) => format!("int {i}"),
            Obj::BigInt => "a large int".into(),
            Obj::Float(f) => format!("float {f}"),
            Obj::Str(s) if s.len() <= 40 => format!("str {s:?}"),
            Obj::Str(_) => "a str".into(),
            Obj::Bytes => "bytes".into(),
            Obj::Global { module, name } => format!("`{module}.{name}`"),
            Obj::Tuple(items) => format!("a tuple of {}", items.len()),
            Obj::List(items) => format!("a list of {}", items.len()),
            Obj::Dict(items) => format!("a dict of {}", items.len()),
            Obj::Set => "a set".into(),
            Obj::Call { callable, .. } => match self.global(*callable) {
                Some((module, name)) => format!("a `{module}.{name}` object"),
                None => "an object".into(),
            },
            Obj::PersId(_) => "a persistent reference".into(),
        }
    }
}

/// Calls that create a dict that `SETITEMS` then fills.
fn is_dict_class(module: &str, name: &str) -> bool {
    matches!(
        (module, name),
        ("collections", "OrderedDict")
            | ("collections", "defaultdict")
            | ("builtins", "dict")
            | ("__builtin__", "dict")
    )
}

struct Vm<'a> {
    data: &'a [u8],
    pos: usize,
    objs: Vec<Obj>,
    stack: Vec<Id>,
    /// Stack lengths at each open `MARK`.
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
}

impl<'a> Vm<'a> {
    fn new(data: &'a [u8]) -> Self {
        Self { data, pos: 0, objs: Vec::new(), stack: Vec::new(), marks: Vec::new(), memo: HashMap::new() }
    }

    fn run(mut self) -> Result<Pickle, String> {
        loop {
            let at = self.pos;
            let Some(&op) = self.data.get(at) else {
                return Err(format!("pickle ends at byte {at} without STOP (truncated)"));
            };
            self.pos += 1;
            match self.step(op) {
                Ok(false) => {}
                Ok(true) => break,
                Err(e) => return Err(format!("pickle opcode 0x{op:02x} at byte {at}: {e}")),
            }
        }
        let root = self.pop().map_err(|e| format!("pickle STOP: {e}"))?;
        Ok(Pickle { objs: self.objs, root })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&end| end <= self.data.len())
            .ok_or_else(|| format!("needs {n} bytes, only {} left (truncated)", self.data.len() - self.pos))?;
        let bytes = &self.data[self.pos..end];
        self.pos = end;
        Ok(bytes)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }

    fn le<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    /// A length prefix as usize (checked against the input by `take`).
    fn len_u32(&mut self) -> Result<usize, String> {
        Ok(u32::from_le_bytes(self.le()?) as usize)
    }

    fn len_u64(&mut self) -> Result<usize, String> {
        usize::try_from(u64::from_le_bytes(self.le()?)).map_err(|_| "length overflows".into())
    }

    fn line(&mut self) -> Result<&'a [u8], String> {
        let rest = &self.data[self.pos..];
        let n = rest.iter().position(|&b| b == b'\n').ok_or("line without newline (truncated)")?;
        self.pos += n + 1;
        Ok(&rest[..n])
    }

    fn utf8(bytes: &[u8]) -> Result<String, String> {
        String::from_utf8(bytes.to_vec()).map_err(|_| "string is not valid UTF-8".into())
    }

    fn new_obj(&mut self, obj: Obj) -> Id {
        self.objs.push(obj);
        self.objs.len() - 1
    }

    fn push(&mut self, obj: Obj) {
        let id = self.new_obj(obj);
        self.stack.push(id);
    }

    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self) -> Result<Id, String> {
        if self.stack.len() <= self.floor() {
            return Err("stack underflow".into());
        }
        self.stack.pop().ok_or_else(|| "stack underflow".into())
    }

    fn top(&self) -> Result<Id, String> {
        if self.stack.len() <= self.floor() {
            return Err("stack underflow".into());
        }
        self.stack.last().copied().ok_or_else(|| "stack underflow".into())
    }

    fn pop_mark(&mut self) -> Result<Vec<Id>, String> {
        let mark = self.marks.pop().ok_or("no MARK to pop to")?;
        Ok(self.stack.split_off(mark))
    }

    fn memo_put(&mut self, index: u64) -> Result<(), String> {
        let id = self.top()?;
        self.memo.insert(index, id);
        Ok(())
    }

    fn memo_get(&mut self, index: u64) -> Result<(), String> {
        let id = *self.memo.get(&index).ok_or_else(|| format!("memo entry {index} was never stored"))?;
        self.stack.push(id);
        Ok(())
    }

    fn call(&mut self, callable: Id, args: Id) {
        let obj = match &self.objs[callable] {
            Obj::Global { module, name } if is_dict_class(module, name) => Obj::Dict(Vec::new()),
            _ => Obj::Call { callable, args },
        };
        self.push(obj);
    }

    /// `SETITEMS` onto the object below the items.
    fn set_items(&mut self, items: Vec<Id>) -> Result<(), String> {
        if !items.len().is_multiple_of(2) {
            return Err("odd number of items for a dict".into());
        }
        let target = self.top()?;
        match &mut self.objs[target] {
            Obj::Dict(entries) => {
                entries.extend(items.chunks_exact(2).map(|kv| (kv[0], kv[1])));
                Ok(())
            }
            // `__setitem__` of an object we do not model: its contents are not needed.
            Obj::Call { .. } => Ok(()),
            _ => Err("SETITEM(S) on something that is not a dict".into()),
        }
    }

    /// `APPEND(S)` onto the object below the items.
    fn append(&mut self, items: Vec<Id>) -> Result<(), String> {
        let target = self.top()?;
        match &mut self.objs[target] {
            Obj::List(list) => {
                list.extend(items);
                Ok(())
            }
            Obj::Call { .. } => Ok(()),
            _ => Err("APPEND(S) on something that is not a list".into()),
        }
    }

    /// Executes one opcode; `Ok(true)` at `STOP`.
    fn step(&mut self, op: u8) -> Result<bool, String> {
        match op {
            // framing and protocol
            0x80 => {
                let proto = self.u8()?;
                if proto > 5 {
                    return Err(format!("unsupported pickle protocol {proto}"));
                }
            }
            0x95 => {
                self.le::<8>()?; // FRAME: a length hint only
            }
            b'.' => return Ok(true),
            // stack manipulation
            b'(' => self.marks.push(self.stack.len()),
            b'0' => {
                // POP: pops an item, or the mark if the current mark region is empty
                if self.stack.len() > self.floor() {
                    self.stack.pop();
                } else {
                    self.pop_mark()?;
                }
            }
            b'1' => {
                self.pop_mark()?;
            }
            b'2' => {
                let id = self.top()?;
                self.stack.push(id);
            }
            // memo
            b'q' => {
                let i = self.u8()?;
                self.memo_put(u64::from(i))?;
            }
            b'r' => {
                let i = u32::from_le_bytes(self.le()?);
                self.memo_put(u64::from(i))?;
            }
            b'p' => {
                let i = parse_decimal(self.line()?)?;
                self.memo_put(i)?;
            }
            0x94 => {
                let i = self.memo.len() as u64;
                self.memo_put(i)?;
            }
            b'h' => {
                let i = self.u8()?;
                self.memo_get(u64::from(i))?;
            }
            b'j' => {
                let i = u32::from_le_bytes(self.le()?);
                self.memo_get(u64::from(i))?;
            }
            b'g' => {
                let i = parse_decimal(self.line()?)?;
                self.memo_get(i)?;
            }
            // constants and numbers
            b'N' => self.push(Obj::None),
            0x88 => self.push(Obj::Bool(true)),
            0x89 => self.push(Obj::Bool(false)),
            b'K' => {
                let v = self.u8()?;
                self.push(Obj::Int(i64::from(v)));
            }
            b'M' => {
                let v = u16::from_le_bytes(self.le()?);
                self.push(Obj::Int(i64::from(v)));
            }
            b'J' => {
                let v = i32::from_le_bytes(self.le()?);
                self.push(Obj::Int(i64::from(v)));
            }
            0x8a => {
                let n = usize::from(self.u8()?);
                let bytes = self.take(n)?;
                self.push(long(bytes));
            }
            0x8b => {
                let n = self.len_u32()?;
                let bytes = self.take(n)?;
                self.push(long(bytes));
            }
            b'G' => {
                let v = f64::from_be_bytes(self.le()?);
                self.push(Obj::Float(v));
            }
            // strings and bytes
            b'X' => {
                let n = self.len_u32()?;
                let s = Self::utf8(self.take(n)?)?;
                self.push(Obj::Str(s));
            }
            0x8c => {
                let n = usize::from(self.u8()?);
                let s = Self::utf8(self.take(n)?)?;
                self.push(Obj::Str(s));
            }
            0x8d => {
                let n = self.len_u64()?;
                let s = Self::utf8(self.take(n)?)?;
                self.push(Obj::Str(s));
            }
            b'U' => {
                // SHORT_BINSTRING (Python 2 str, decoded as text)
                let n = usize::from(self.u8()?);
                let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                self.push(Obj::Str(s));
            }
            b'T' => {
                let n = self.len_u32()?;
                let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                self.push(Obj::Str(s));
            }
            b'C' => {
                let n = usize::from(self.u8()?);
                self.take(n)?;
                self.push(Obj::Bytes);
            }
            b'B' => {
                let n = self.len_u32()?;
                self.take(n)?;
                self.push(Obj::Bytes);
            }
            0x8e | 0x96 => {
                let n = self.len_u64()?;
                self.take(n)?;
                self.push(Obj::Bytes);
            }
            // containers
            b')' => self.push(Obj::Tuple(Vec::new())),
            0x85..=0x87 => {
                let n = usize::from(op - 0x84);
                if self.stack.len() < self.floor() + n {
                    return Err("stack underflow".into());
                }
                let items = self.stack.split_off(self.stack.len() - n);
                self.push(Obj::Tuple(items));
            }
            b't' => {
                let items = self.pop_mark()?;
                self.push(Obj::Tuple(items));
            }
            b']' => self.push(Obj::List(Vec::new())),
            b'l' => {
                let items = self.pop_mark()?;
                self.push(Obj::List(items));
            }
            b'a' => {
                let item = self.pop()?;
                self.append(vec![item])?;
            }
            b'e' => {
                let items = self.pop_mark()?;
                self.append(items)?;
            }
            b'}' => self.push(Obj::Dict(Vec::new())),
            b'd' => {
                let items = self.pop_mark()?;
                if !items.len().is_multiple_of(2) {
                    return Err("odd number of items for a dict".into());
                }
                let entries = items.chunks_exact(2).map(|kv| (kv[0], kv[1])).collect();
                self.push(Obj::Dict(entries));
            }
            b's' => {
                let value = self.pop()?;
                let key = self.pop()?;
                self.set_items(vec![key, value])?;
            }
            b'u' => {
                let items = self.pop_mark()?;
                self.set_items(items)?;
            }
            0x8f => self.push(Obj::Set),
            0x90 => {
                self.pop_mark()?;
                match self.objs[self.top()?] {
                    Obj::Set | Obj::Call { .. } => {}
                    _ => return Err("ADDITEMS on something that is not a set".into()),
                }
            }
            0x91 => {
                self.pop_mark()?;
                self.push(Obj::Set);
            }
            // objects
            b'c' => {
                let module = Self::utf8(self.line()?)?;
                let name = Self::utf8(self.line()?)?;
                self.push(Obj::Global { module, name });
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                let (Obj::Str(module), Obj::Str(name)) = (&self.objs[module], &self.objs[name]) else {
                    return Err("STACK_GLOBAL needs two strings".into());
                };
                let obj = Obj::Global { module: module.clone(), name: name.clone() };
                self.push(obj);
            }
            b'R' | 0x81 => {
                let args = self.pop()?;
                let callable = self.pop()?;
                self.call(callable, args);
            }
            0x92 => {
                let _kwargs = self.pop()?;
                let args = self.pop()?;
                let callable = self.pop()?;
                self.call(callable, args);
            }
            b'b' => {
                // BUILD sets the state of the object below; the object keeps its identity.
                self.pop()?;
                self.top()?;
            }
            b'Q' => {
                let pid = self.pop()?;
                self.push(Obj::PersId(pid));
            }
            b'P' => {
                let pid = String::from_utf8_lossy(self.line()?).into_owned();
                let pid = self.new_obj(Obj::Str(pid));
                self.push(Obj::PersId(pid));
            }
            other => {
                let name = match other {
                    b'I' | b'L' | b'F' | b'S' | b'V' => "a protocol-0 text opcode",
                    b'i' | b'o' => "a protocol-0 instance opcode",
                    0x82..=0x84 => "an extension-registry opcode",
                    0x97 | 0x98 => "an out-of-band buffer opcode",
                    _ => "an unknown opcode",
                };
                return Err(format!("{name} (not supported)"));
            }
        }
        Ok(false)
    }
}

/// A little-endian two's complement integer (`LONG1`/`LONG4`).
fn long(bytes: &[u8]) -> Obj {
    match bytes.len() {
        0 => Obj::Int(0),
        n if n <= 8 => {
            let fill = if bytes[n - 1] & 0x80 != 0 { 0xff } else { 0 };
            let mut buf = [fill; 8];
            buf[..n].copy_from_slice(bytes);
            Obj::Int(i64::from_le_bytes(buf))
        }
        _ => Obj::BigInt,
    }
}

fn parse_decimal(line: &[u8]) -> Result<u64, String> {
    std::str::from_utf8(line).ok().and_then(|s| s.trim().parse().ok()).ok_or_else(|| "bad decimal memo index".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(bytes: &[u8]) -> Result<Pickle, String> {
        Pickle::parse(bytes)
    }

    #[test]
    fn memo_shares_objects_and_setitems_fills_the_memoized_dict() {
        // {"a": (1,), "b": <memo 1>} where memo 1 is the tuple
        let p = parse(b"\x80\x02}q\x00(X\x01\x00\x00\x00aK\x01\x85q\x01X\x01\x00\x00\x00bh\x01u.").unwrap();
        let Obj::Dict(items) = p.get(p.root) else { panic!("{:?}", p.get(p.root)) };
        assert_eq!(items.len(), 2);
        assert_eq!(items[0].1, items[1].1, "BINGET must return the same object");
        assert_eq!(p.tuple(items[0].1).map(|t| p.int(t[0])), Some(Some(1)));
    }

    #[test]
    fn ordered_dict_reduce_becomes_a_dict() {
        let p = parse(b"\x80\x02ccollections\nOrderedDict\n)R(X\x01\x00\x00\x00kK\x07u.").unwrap();
        let Obj::Dict(items) = p.get(p.root) else { panic!() };
        assert_eq!(p.str(items[0].0), Some("k"));
        assert_eq!(p.int(items[0].1), Some(7));
    }

    #[test]
    fn long1_is_sign_extended_and_wide_longs_do_not_overflow() {
        let p = parse(b"\x8a\x02\x00\xff.").unwrap();
        assert_eq!(p.int(p.root), Some(-256));
        let p = parse(b"\x8a\x09\x01\x02\x03\x04\x05\x06\x07\x08\x09.").unwrap();
        assert_eq!(p.get(p.root), &Obj::BigInt);
        let p = parse(b"\x8a\x00.").unwrap();
        assert_eq!(p.int(p.root), Some(0));
    }

    #[test]
    fn protocol_4_opcodes() {
        // FRAME, SHORT_BINUNICODE, MEMOIZE, STACK_GLOBAL, EMPTY_SET, ADDITEMS
        let p = parse(
            b"\x80\x04\x95\x10\x00\x00\x00\x00\x00\x00\x00\x8c\x05torch\x94\x8c\x04Size\x94\x93\x8f(K\x01\x90\x86.",
        )
        .unwrap();
        let t = p.tuple(p.root).unwrap();
        assert_eq!(p.global(t[0]), Some(("torch", "Size")));
        assert_eq!(p.get(t[1]), &Obj::Set);
    }

    #[test]
    fn malformed_inputs_are_errors() {
        for (bytes, needle) in [
            (&b""[..], "without STOP"),
            (b"\x80\x02}", "without STOP"),
            (b"X\xff\xff\xff\xff", "truncated"),
            (b"h\x05.", "never stored"),
            (b"t.", "no MARK"),
            (b"(0t.", "no MARK"),
            (b"(s.", "underflow"),
            (b"K\x01K\x02K\x03s.", "not a dict"),
            (b"\x80\x06.", "protocol 6"),
            (b"I1\n.", "protocol-0"),
            (b"\xfe", "unknown opcode"),
            (b"(K\x01d.", "odd number"),
            (b"q\x00.", "underflow"),
            (b"X\x02\x00\x00\x00\xff\xfe.", "UTF-8"),
            (b"cfoo", "newline"),
            (b".", "STOP"),
        ] {
            let err = parse(bytes).unwrap_err();
            assert!(err.contains(needle), "{bytes:?}: {err}");
        }
    }

    #[test]
    fn mark_regions_protect_the_stack_below() {
        // K1 ( R : REDUCE inside a mark region may not pop the K1 below the mark
        assert!(parse(b"K\x01(K\x02R.").unwrap_err().contains("underflow"));
    }
}
