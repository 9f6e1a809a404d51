#!/usr/bin/env python3
"""Fails on an import circle between the modules of a workspace crate.

Modules are a crate's top-level ones (`src/<m>.rs` or `src/<m>/...`); module m depends on n when
m's code (comments stripped) names `crate::n`, a `use crate::{n::..}` group included. A circle
(m -> n -> m, or longer) means neither module can be read, tested or moved without the other:
put what both need in a module of its own. On 7d6f9ff it found control's board -> service ->
board, service -> operator -> service, service -> swap -> service, devices' hipnuc -> imu ->
hipnuc and shm_types' bus -> place -> bus.
"""
import os,re,sys,glob
root=os.path.realpath(sys.argv[1] if len(sys.argv)>1 else os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
bad=[]
crates=0
for cargo in sorted(glob.glob(f'{root}/**/Cargo.toml',recursive=True)):
    rel=os.path.relpath(cargo,root)
    if rel.startswith('target') or any(part.startswith('.') for part in rel.split(os.sep)): continue
    src=os.path.join(os.path.dirname(cargo),'src')
    if not os.path.isdir(src): continue
    crates+=1
    files={}
    for f in glob.glob(f'{src}/**/*.rs',recursive=True):
        parts=os.path.relpath(f,src)[:-3].split(os.sep)
        if parts[0] in ('bin','lib','main'): continue
        files.setdefault(parts[0],[]).append(f)
    mods=set(files)
    graph={}
    for mod,fs in files.items():
        deps=graph.setdefault(mod,set())
        for f in fs:
            text='\n'.join(l.split('//')[0] for l in open(f))
            for m in re.findall(r'\bcrate::(\w+)',text):
                deps.add(m)
            for g in re.findall(r'\bcrate::\{([^;]*)\}',text):
                for m in re.findall(r'(?:^|[{,])\s*(\w+)',g):
                    deps.add(m)
        deps.discard(mod)
        graph[mod]={d for d in deps if d in mods}
    seen=set()
    def dfs(n,stack):
        for d in sorted(graph.get(n,())):
            if d in stack:
                cyc=stack[stack.index(d):]+[d]
                key=frozenset(cyc)
                if key not in seen:
                    seen.add(key); bad.append((os.path.relpath(os.path.dirname(cargo),root),cyc))
            else:
                dfs(d,stack+[d])
    for n in sorted(graph): dfs(n,[n])
for c,cyc in bad: print(f'{c}: '+' -> '.join(cyc))
print(f'import circles: {len(bad)} ({crates} crates read)')
sys.exit(1 if bad else 0)
