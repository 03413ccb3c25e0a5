package main

import (
	"bytes"
	"fmt"
	"os"
	"path/filepath"
	"sort"
	"strings"
	"text/template"
)

// Release is the .Release object.
type Release struct {
	Name      string
	Namespace string
}

// Chart is a chart's templates, parsed into one template set so that `include` works across files.
type Chart struct {
	// Name is the chart directory's base name, used in "# Source:" lines as Helm does.
	Name string
	// files holds template file names relative to the chart, sorted.
	files []string
	// sources holds each file's text.
	sources map[string]string
}

// Output is a rendered chart.
type Output struct {
	// Manifests are the rendered documents, each led by "---" and a "# Source:" comment.
	Manifests string
	// Notes is the rendered NOTES.txt ("" when the chart has none).
	Notes string
}

const notesFile = "templates/NOTES.txt"

// LoadChart reads every file under DIR/templates.
func LoadChart(dir string) (*Chart, error) {
	c := &Chart{Name: filepath.Base(filepath.Clean(dir)), sources: map[string]string{}}
	root := filepath.Join(dir, "templates")
	err := filepath.Walk(root, func(path string, info os.FileInfo, err error) error {
		if err != nil {
			return err
		}
		if info.IsDir() {
			return nil
		}
		rel, err := filepath.Rel(dir, path)
		if err != nil {
			return err
		}
		data, err := os.ReadFile(path)
		if err != nil {
			return err
		}
		rel = filepath.ToSlash(rel)
		c.files = append(c.files, rel)
		c.sources[rel] = string(data)
		return nil
	})
	if err != nil {
		return nil, fmt.Errorf("reading templates: %w", err)
	}
	if len(c.files) == 0 {
		return nil, fmt.Errorf("no templates under %s", root)
	}
	sort.Strings(c.files)
	return c, nil
}

// isPartial says whether a file only defines named templates (Helm: a base name starting with "_").
func isPartial(name string) bool {
	return strings.HasPrefix(filepath.Base(name), "_")
}

// chartObject maps Chart.yaml's keys to the capitalised fields Helm exposes (.Chart.Name, ...).
func chartObject(meta map[string]interface{}) map[string]interface{} {
	out := map[string]interface{}{}
	for k, v := range meta {
		if k == "" {
			continue
		}
		out[strings.ToUpper(k[:1])+k[1:]] = v
	}
	return out
}

// Render executes every non-partial template with the given values.
func (c *Chart) Render(values, meta map[string]interface{}, rel Release) (*Output, error) {
	root := template.New(c.Name).Option("missingkey=error")
	funcs := funcMap(root)
	root.Funcs(funcs)
	for _, f := range c.files {
		if _, err := root.New(f).Parse(c.sources[f]); err != nil {
			return nil, fmt.Errorf("parsing %s: %w", f, err)
		}
	}
	data := map[string]interface{}{
		"Values": values,
		"Chart":  chartObject(meta),
		"Release": map[string]interface{}{
			"Name":      rel.Name,
			"Namespace": rel.Namespace,
			"Service":   "Helm",
			"IsInstall": true,
			"IsUpgrade": false,
			"Revision":  1,
		},
	}
	var manifests strings.Builder
	out := &Output{}
	for _, f := range c.files {
		if isPartial(f) {
			continue
		}
		var buf bytes.Buffer
		if err := root.ExecuteTemplate(&buf, f, data); err != nil {
			return nil, fmt.Errorf("rendering %s: %w", f, err)
		}
		text := buf.String()
		if f == notesFile {
			out.Notes = text
			continue
		}
		if strings.TrimSpace(text) == "" {
			continue // Helm skips templates that render to nothing (e.g. a disabled HPA).
		}
		fmt.Fprintf(&manifests, "---\n# Source: %s/%s\n%s\n", c.Name, f, strings.TrimRight(text, "\n"))
	}
	out.Manifests = manifests.String()
	return out, nil
}

// mergeValues merges src over dst with Helm's rules: maps merge recursively, other values replace,
// and an explicit null deletes the key.
func mergeValues(dst, src map[string]interface{}) map[string]interface{} {
	out := make(map[string]interface{}, len(dst))
	for k, v := range dst {
		out[k] = v
	}
	for k, v := range src {
		if v == nil {
			delete(out, k)
			continue
		}
		sm, sok := v.(map[string]interface{})
		dm, dok := out[k].(map[string]interface{})
		if sok && dok {
			out[k] = mergeValues(dm, sm)
		} else {
			out[k] = v
		}
	}
	return out
}
