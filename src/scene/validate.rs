//! [`Scene::validate`]: the value checks a parsed scene must pass (physical ranges, kernel
//! ratios, geometry inside the domain, size caps), each error naming its key and the fix.

use super::*;

impl Scene {
    /// Value checks; `file` names the scene in errors.
    pub fn validate(&self, file: &str) -> Result<(), SceneError> {
        let bad = |key: &str, message: String| SceneError::Invalid {
            file: file.into(),
            key: key.into(),
            message,
        };
        let d = self.dim;
        if d != 2 && d != 3 {
            return Err(bad("dim", format!("must be 2 or 3, got {d}")));
        }
        let pos = |key: &str, v: f64| -> Result<(), SceneError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(
                    key,
                    format!("must be a positive number, got {v}{}", not_finite(v)),
                ))
            }
        };
        let nonneg = |key: &str, v: f64| -> Result<(), SceneError> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(bad(
                    key,
                    format!("must be zero or positive, got {v}{}", not_finite(v)),
                ))
            }
        };
        let vec_len = |key: &str, v: &[f64], n: usize| -> Result<(), SceneError> {
            if v.len() != n {
                return Err(bad(
                    key,
                    format!("needs {n} components for dim = {d}, got {}", v.len()),
                ));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(bad(
                    key,
                    format!(
                        "has a non-finite component (NaN or inf) in {v:?}; write finite numbers"
                    ),
                ));
            }
            Ok(())
        };
        pos("spacing", self.spacing)?;
        pos("dt", self.dt)?;
        nonneg("end_time", self.end_time)?;
        let steps = self.end_time / self.dt;
        if steps > MAX_STEPS {
            return Err(bad(
                "end_time",
                format!(
                    "end_time / dt = {} / {} = {steps:.3e} steps, above the cap of {MAX_STEPS:.0e}; raise `dt` or shorten `end_time`",
                    short(self.end_time),
                    short(self.dt)
                ),
            ));
        }
        for (key, ratio) in [
            ("kernel.attraction", self.kernel.attraction),
            ("kernel.pressure", self.kernel.pressure),
            ("kernel.viscosity", self.kernel.viscosity),
        ] {
            if !(ratio > 1.0 && ratio <= MAX_KERNEL_RATIO) {
                return Err(bad(
                    key,
                    format!("must be above 1 and at most {MAX_KERNEL_RATIO} (a radius in spacings: at 1 or less no lattice neighbour lies inside the kernel; the usual values are 3.5, 1.75, 3.5), got {ratio}"),
                ));
            }
        }
        if let Some(b) = self.kernel.core {
            if !(0.0..=1.0).contains(&b) {
                return Err(bad(
                    "kernel.core",
                    format!("must be at least 0 (off) and at most 1 (the repulsive core's stiffness as a fraction of the smaller bulk_modulus of a pair; 0.02 is a usual value), got {b}"),
                ));
            }
        }
        if let Some(r) = self.kernel.core_radius {
            if self.kernel.core.is_none() {
                return Err(bad(
                    "kernel.core_radius",
                    "applies only with the repulsive core; remove it or set kernel.core".into(),
                ));
            }
            if !(r > 0.0 && r <= 0.8) {
                return Err(bad(
                    "kernel.core_radius",
                    format!("must be above 0 and at most 0.8 (the core's radius in spacings; its damping reaches 1.2 times as far, which must stay inside the lattice's nearest-neighbour distance; the default is {CORE_RADIUS}), got {r}"),
                ));
            }
        }
        match self.kernel.elastic() {
            ElasticKernel::Pressure => {
                for (key, v) in [
                    ("kernel.elastic_width", self.kernel.elastic_width),
                    ("kernel.elastic_radius", self.kernel.elastic_radius),
                    ("kernel.elastic_stabiliser", self.kernel.elastic_stabiliser),
                ] {
                    if v.is_some() {
                        return Err(bad(
                            key,
                            "applies only to the Gaussian elastic kernel; remove it or set kernel.elastic = \"gaussian\"".into(),
                        ));
                    }
                }
            }
            ElasticKernel::Gaussian => {
                let h = self.kernel.elastic_width.unwrap_or(ELASTIC_WIDTH);
                let r = self.kernel.elastic_radius.unwrap_or(ELASTIC_RADIUS);
                if !(0.5..=MAX_KERNEL_RATIO).contains(&h) {
                    return Err(bad(
                        "kernel.elastic_width",
                        format!("must be at least 0.5 and at most {MAX_KERNEL_RATIO} (the Gaussian's width h_e in spacings; the default is {ELASTIC_WIDTH}), got {h}"),
                    ));
                }
                if let Some(a) = self.kernel.elastic_stabiliser {
                    if !(0.0..=10.0).contains(&a) {
                        return Err(bad(
                            "kernel.elastic_stabiliser",
                            format!("must be at least 0 (off) and at most 10 (the stabiliser's stiffness as a multiple of each material's bulk_modulus), got {a}"),
                        ));
                    }
                }
                if !(2.5 * h..=MAX_KERNEL_RATIO).contains(&r) {
                    return Err(bad(
                        "kernel.elastic_radius",
                        format!("must be at least 2.5 × kernel.elastic_width = {} (the Gaussian is cut off there) and at most {MAX_KERNEL_RATIO}; the default is {ELASTIC_RADIUS}, got {r}", 2.5 * h),
                    ));
                }
            }
        }
        if let Some(g) = &self.gravity {
            vec_len("gravity", g, d)?;
        }
        vec_len("domain.min", &self.domain.min, d)?;
        vec_len("domain.max", &self.domain.max, d)?;
        if !self.domain.periodic.is_empty() && self.domain.periodic.len() != d {
            return Err(bad(
                "domain.periodic",
                format!(
                    "needs {d} entries (one per axis), got {}",
                    self.domain.periodic.len()
                ),
            ));
        }
        for k in 0..d {
            if self.domain.max[k] <= self.domain.min[k] {
                return Err(bad(
                    "domain.max",
                    format!("must exceed domain.min on axis {k}"),
                ));
            }
            if self.periodic(k) {
                let width = self.domain.max[k] - self.domain.min[k];
                let r_max = self.r_max();
                if width < 2.0 * r_max * (1.0 - 1e-9) {
                    // rounded to 9 significant digits for the message (0.7, not 0.7000000000000001)
                    let two_r = {
                        let scale = 10f64.powi(8 - (2.0 * r_max).log10().floor() as i32);
                        let r = (2.0 * r_max * scale).round() / scale;
                        if r.is_finite() && r > 0.0 {
                            r
                        } else {
                            2.0 * r_max
                        }
                    };
                    return Err(bad(
                        "domain.periodic",
                        format!("periodic axis {k} is {width} wide, less than two neighbour cells (2 R_max = 2 max(R_A, 2 R_P, R_V, R_E) = {two_r}): a particle would meet the same neighbour twice; widen [domain] on axis {k} to at least {two_r}, make the axis non-periodic, or use a narrower elastic kernel (kernel.elastic_radius, or kernel.elastic = \"pressure\")"),
                    ));
                }
                let w = width / self.spacing;
                if (w - w.round()).abs() > 1e-6 {
                    return Err(bad(
                        "domain.periodic",
                        format!("periodic axis {k} has width {} which is not a whole number of spacings ({w:.4}); make it a multiple of `spacing`", self.domain.max[k] - self.domain.min[k]),
                    ));
                }
            }
        }
        if self.phases.is_empty() {
            return Err(bad("phase", "the scene defines no [[phase]]".into()));
        }
        let mut names = std::collections::BTreeSet::new();
        let check_material = |key: &str, m: &Material| -> Result<(), SceneError> {
            pos(&format!("{key}.density"), m.density)?;
            nonneg(&format!("{key}.shear_viscosity"), m.shear_viscosity)?;
            nonneg(&format!("{key}.bulk_modulus"), m.bulk_modulus)?;
            nonneg(&format!("{key}.bulk_viscosity"), m.bulk_viscosity)?;
            nonneg(&format!("{key}.surface_tension"), m.surface_tension)
        };
        for (i, p) in self.phases.iter().enumerate() {
            let key = format!("phase[{i}] ({})", p.name);
            check_material(&key, p)?;
            if let Some(f) = &p.body_force {
                vec_len(&format!("{key}.body_force"), f, d)?;
            }
            if !names.insert(p.name.clone()) {
                return Err(bad(
                    &format!("{key}.name"),
                    "is used twice; phase and wall names must be unique".into(),
                ));
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            let key = format!("wall[{i}] ({})", w.name);
            check_material(&key, &w.material())?;
            if !names.insert(w.name.clone()) {
                return Err(bad(
                    &format!("{key}.name"),
                    "is used twice; phase and wall names must be unique".into(),
                ));
            }
            self.check_shape(file, &format!("{key}.geometry"), &w.geometry, w.layers)?;
            if let Some(v) = &w.velocity {
                vec_len(&format!("{key}.velocity"), v, d)?;
            }
            if let Some(v) = &w.angular_velocity {
                vec_len(
                    &format!("{key}.angular_velocity"),
                    v,
                    if d == 2 { 1 } else { 3 },
                )?;
            }
            if let Some(v) = &w.center {
                vec_len(&format!("{key}.center"), v, d)?;
            }
        }
        if self.regions.is_empty() {
            return Err(bad(
                "region",
                "the scene defines no [[region]] to fill with fluid".into(),
            ));
        }
        for (i, r) in self.regions.iter().enumerate() {
            let key = format!("region[{i}]");
            if !self.phases.iter().any(|p| p.name == r.phase) {
                let wall = self.walls.iter().any(|w| w.name == r.phase);
                return Err(bad(
                    &format!("{key}.phase"),
                    format!(
                        "names no [[phase]]: `{}`{}; the phases are: {}",
                        r.phase,
                        if wall {
                            " (that is a [[wall]]; regions hold fluid)"
                        } else {
                            ""
                        },
                        self.phase_names()
                    ),
                ));
            }
            if let Shape::Tank { .. } = r.geometry {
                return Err(bad(
                    &format!("{key}.geometry.shape"),
                    "`tank` is a wall geometry; use box, circle, sphere or cylinder".into(),
                ));
            }
            self.check_shape(file, &format!("{key}.geometry"), &r.geometry, 0)?;
            if let Some(v) = &r.velocity {
                vec_len(&format!("{key}.velocity"), v, d)?;
            }
            if let Some(v) = &r.angular_velocity {
                vec_len(
                    &format!("{key}.angular_velocity"),
                    v,
                    if d == 2 { 1 } else { 3 },
                )?;
            }
            if let Some(g) = &r.velocity_gradient {
                if g.len() != d {
                    return Err(bad(
                        &format!("{key}.velocity_gradient"),
                        format!(
                            "needs {d} rows of {d} numbers (a {d}x{d} matrix), got {} rows",
                            g.len()
                        ),
                    ));
                }
                for (a, row) in g.iter().enumerate() {
                    vec_len(&format!("{key}.velocity_gradient[{a}]"), row, d)?;
                }
            }
        }
        for (a, row) in &self.interaction {
            if self.type_index(a).is_none() {
                return Err(bad(
                    &format!("interaction.{a}"),
                    format!(
                        "`{a}` names no phase or wall; defined: {}",
                        self.material_names()
                    ),
                ));
            }
            for (b, w) in row {
                if self.type_index(b).is_none() {
                    return Err(bad(
                        &format!("interaction.{a}.{b}"),
                        format!(
                            "`{b}` names no phase or wall; defined: {}",
                            self.material_names()
                        ),
                    ));
                }
                if !(0.0..=1.0).contains(w) {
                    return Err(bad(
                        &format!("interaction.{a}.{b}"),
                        format!("the surface-tension weight beta must be between 0 (`{a}` sees `{b}` as void) and 1 (as its own kind), got {w}"),
                    ));
                }
            }
        }
        nonneg("output.interval", self.output.interval)?;
        nonneg("output.checkpoint_every", self.output.checkpoint_every)?;
        for f in &self.output.fields {
            if !Output::ALL_FIELDS.contains(&f.as_str()) {
                return Err(bad(
                    "output.fields",
                    format!(
                        "unknown field `{f}`; known: {}",
                        Output::ALL_FIELDS.join(", ")
                    ),
                ));
            }
        }
        pos("solver.rtol", self.solver.rtol)?;
        pos("solver.schur_rtol", self.solver.schur_rtol)?;
        if self.solver.max_iterations == 0 {
            return Err(bad("solver.max_iterations", "must be at least 1".into()));
        }
        if self.solver.formulation == Some(Formulation::Mixed)
            && self.solver.backend != Backend::Petsc
        {
            return Err(bad(
                "solver.formulation",
                format!(
                    "the mixed formulation is solved by PETSc (PCFIELDSPLIT over the fields u and p), but the backend is `{}`: add --solver petsc, or keep formulation = \"velocity\" (the native pressure-Schur preconditioner is the native counterpart)",
                    self.solver.backend
                ),
            ));
        }
        if self.solver.petsc.pc_lag == Some(0) {
            return Err(bad(
                "solver.petsc.pc_lag",
                "must be at least 1 (1 rebuilds the preconditioner every step)".into(),
            ));
        }
        self.check_sizes(file)
    }

    /// The particle cap in force (`max_particles`, default [`DEFAULT_MAX_PARTICLES`]).
    pub fn particle_cap(&self) -> u64 {
        self.max_particles.unwrap_or(DEFAULT_MAX_PARTICLES)
    }

    /// Upper bound on the particles the scene creates: the lattice sites of every region's and
    /// wall's bounding box, clipped to the domain (overlaps counted twice). Needs the shapes'
    /// component counts checked, as [`Scene::validate`] does first.
    pub fn estimated_particles(&self) -> f64 {
        let regions = self
            .regions
            .iter()
            .map(|r| fill::bounding_sites(self, &r.geometry, 0.0));
        let walls = self
            .walls
            .iter()
            .map(|w| fill::bounding_sites(self, &w.geometry, w.layers as f64 * self.spacing));
        regions.chain(walls).sum()
    }

    /// Cells of the neighbour search grid (`floor(W_k / R_max)` per axis, at least 1).
    pub fn neighbour_cells(&self) -> f64 {
        let r_max = self.r_max();
        (0..self.dim)
            .map(|k| {
                ((self.domain.max[k] - self.domain.min[k]) / r_max)
                    .floor()
                    .max(1.0)
            })
            .product()
    }

    /// Refuses absurd sizes before anything is allocated, then every region or wall that
    /// selects no lattice site.
    fn check_sizes(&self, file: &str) -> Result<(), SceneError> {
        let bad = |key: String, message: String| SceneError::Invalid {
            file: file.into(),
            key,
            message,
        };
        let cap = self.particle_cap();
        let n = self.estimated_particles();
        if n > cap as f64 {
            return Err(bad(
                "spacing".into(),
                format!("the regions and walls would hold up to {n:.3e} particles at spacing {}, above the cap of {cap}; increase `spacing`, shrink the shapes, or raise the cap with `max_particles = N` (or --set max_particles=N)", self.spacing),
            ));
        }
        let cells = self.neighbour_cells();
        if cells > cap as f64 {
            return Err(bad(
                "domain".into(),
                format!("the domain spans {cells:.3e} neighbour-search cells (of size R_max), above the cap of {cap}; shrink [domain] to the fluid and walls, or raise the cap with `max_particles = N`"),
            ));
        }
        // the first site found will do: counting them all takes minutes for a raised cap
        let empty = |shape: &Shape, thickness: f64| {
            !if self.dim == 2 {
                fill::has_lattice_site::<2>(self, shape, thickness)
            } else {
                fill::has_lattice_site::<3>(self, shape, thickness)
            }
        };
        let hint = format!(
            "it must contain at least one lattice site domain.min + (m + 1/2) * spacing (spacing {}); enlarge or move it",
            self.spacing
        );
        for (i, r) in self.regions.iter().enumerate() {
            if empty(&r.geometry, 0.0) {
                return Err(bad(
                    format!("region[{i}].geometry"),
                    format!("holds no particle (phase `{}`): {hint}", r.phase),
                ));
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            if empty(&w.geometry, w.layers as f64 * self.spacing) {
                return Err(bad(
                    format!("wall[{i}] ({}).geometry", w.name),
                    format!(
                        "holds no particle: {hint}{}",
                        if matches!(w.geometry, Shape::Tank { .. }) {
                            " (a tank needs layers >= 1)"
                        } else {
                            ""
                        }
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The phase names, for messages.
    fn phase_names(&self) -> String {
        let names: Vec<String> = self
            .phases
            .iter()
            .map(|p| format!("`{}`", p.name))
            .collect();
        names.join(", ")
    }

    /// The phase and wall names, for messages.
    fn material_names(&self) -> String {
        let names: Vec<String> = self
            .materials()
            .iter()
            .map(|m| format!("`{}`", m.name))
            .collect();
        names.join(", ")
    }

    /// Checks a shape's component counts, sizes and that it lies inside the domain.
    fn check_shape(
        &self,
        file: &str,
        key: &str,
        s: &Shape,
        layers: usize,
    ) -> Result<(), SceneError> {
        let d = self.dim;
        let bad = |k: &str, message: String| SceneError::Invalid {
            file: file.into(),
            key: if k.is_empty() {
                key.to_string()
            } else {
                format!("{key}.{k}")
            },
            message,
        };
        let len = |k: &str, v: &[f64], n: usize| {
            if v.len() != n {
                Err(bad(
                    k,
                    format!("needs {n} components for dim = {d}, got {}", v.len()),
                ))
            } else if v.iter().any(|x| !x.is_finite()) {
                Err(bad(
                    k,
                    format!(
                        "has a non-finite component (NaN or inf) in {v:?}; write finite numbers"
                    ),
                ))
            } else {
                Ok(())
            }
        };
        let positive = |radius: f64| {
            if !radius.is_finite() || radius <= 0.0 {
                Err(bad(
                    "radius",
                    format!("must be a positive finite number, got {radius}"),
                ))
            } else {
                Ok(())
            }
        };
        match s {
            Shape::Box { min, max } => {
                len("min", min, d)?;
                len("max", max, d)?;
            }
            Shape::Tank { min, max, open } => {
                len("min", min, d)?;
                len("max", max, d)?;
                for o in open {
                    if crate::scene::fill::parse_face(o, d).is_none() {
                        return Err(bad(
                            "open",
                            format!("`{o}` is not a face; write -x, +x, -y, +y (and -z, +z in 3D)"),
                        ));
                    }
                }
            }
            Shape::Circle { center, radius } => {
                len("center", center, d)?;
                positive(*radius)?;
            }
            Shape::Cylinder {
                center,
                radius,
                axis,
                start,
                end,
            } => {
                len("center", center, d)?;
                positive(*radius)?;
                for (k, v) in [("start", start), ("end", end)] {
                    if !v.is_finite() {
                        return Err(bad(k, format!("must be a finite number, got {v}")));
                    }
                }
                if *axis >= d {
                    return Err(bad("axis", format!("must be 0..{}, got {axis}", d - 1)));
                }
            }
        }
        let (lo, hi) = s.bounds(d, layers as f64 * self.spacing);
        for k in 0..d {
            if hi[k] < lo[k] {
                return Err(bad("max", format!("is below min on axis {k}")));
            }
            let eps = 1e-9 * self.spacing;
            if !self.periodic(k)
                && (lo[k] < self.domain.min[k] - eps || hi[k] > self.domain.max[k] + eps)
            {
                return Err(bad(
                    "",
                    format!(
                        "extends outside the domain on axis {k}: [{}, {}] is not inside [{}, {}]; enlarge [domain] or move the shape",
                        lo[k], hi[k], self.domain.min[k], self.domain.max[k]
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// " (NaN and inf are not numbers a scene takes)" for a non-finite `v`, else "".
fn not_finite(v: f64) -> &'static str {
    if v.is_finite() {
        ""
    } else {
        " (NaN and inf are not numbers a scene takes)"
    }
}

/// `v` as Rust prints it when that is short (`0.1`, `2000`), else in exponent form (`1e-300`).
fn short(v: f64) -> String {
    let plain = v.to_string();
    if plain.len() <= 8 {
        plain
    } else {
        format!("{v:e}")
    }
}
