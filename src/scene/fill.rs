//! fill
/// Parses a face name like `+y` into (axis, upper side).
pub fn parse_face(s: &str, dim: usize) -> Option<(usize, bool)> {
    let (sign, axis) = s.split_at(1);
    let upper = match sign { "+" => true, "-" => false, _ => return None };
    let k = match axis { "x" => 0, "y" => 1, "z" => 2, _ => return None };
    (k < dim).then_some((k, upper))
}
